import sys

from marie_bridge.server import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
