//! The Python environment bridge: a [`MultiAgentEnv`] served by `python -m marie_bridge` in a child
//! process, over a framed binary protocol on its stdin/stdout (see [`protocol`] and `docs/bridge.md`).
//!
//! Environment specs read `python:<adapter>:<name>`:
//! `python:pettingzoo:mpe2.simple_spread_v3`, `python:mamujoco:HalfCheetah-2x3`, `python:smax:3m`,
//! `python:smac:3m`, and `python:test:<mode>` (the bridge's own test env).
//!
//! Nothing from the child is trusted: frames are size-checked before allocation and must match the
//! handshake exactly; a Python exception comes back as [`EnvError::PythonException`] with its traceback;
//! a process that dies gives [`EnvError::ProcessDied`] with its exit status and the tail of its stderr;
//! one that does not answer within the timeout is killed and gives [`EnvError::Timeout`].

pub mod binning;
pub mod protocol;

#[cfg(target_endian = "big")]
compile_error!(
    "the bridge protocol sends raw little-endian arrays; big-endian hosts are not supported"
);

use std::collections::VecDeque;
use std::io::{BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::env::{validate_actions, EnvError, EnvSpec, MultiAgentEnv, Observation, Step};
use protocol::{ErrorMsg, Hello, ReadError, Sizes};

/// Default interpreter when neither `--python` nor `MARIE_PYTHON` says otherwise and no
/// `.venv-bridge` is found.
pub const DEFAULT_PYTHON: &str = "python3";
/// The venv that `python/install.sh` creates, relative to the repository root.
pub const VENV_PYTHON: &str = ".venv-bridge/bin/python";
const STDERR_TAIL_BYTES: usize = 16 * 1024;

/// How to start one bridge process.
#[derive(Clone, Debug)]
pub struct BridgeOptions {
    /// Interpreter to run; `"auto"` resolves with [`resolve_python`].
    pub python: String,
    pub adapter: String,
    pub name: String,
    /// `key=value` pairs handed to the adapter (`--env-arg` on the command line).
    pub args: Vec<String>,
    /// Folder that holds the `marie_bridge` package; default: `$MARIE_BRIDGE_PATH`, else `python/` of
    /// this crate's source tree.
    pub python_path: Option<PathBuf>,
    /// Limit for the process to start and send its handshake (imports of mujoco/jax take seconds).
    pub startup_timeout: Duration,
    /// Limit for every reset and step answer.
    pub step_timeout: Duration,
    /// Largest frame accepted from Python.
    pub max_frame_bytes: usize,
    /// Copy the child's stderr to ours as it comes (it is always kept, last 16 KiB, for error messages).
    pub forward_stderr: bool,
}

impl BridgeOptions {
    pub fn new(adapter: &str, name: &str) -> Self {
        BridgeOptions {
            python: "auto".into(),
            adapter: adapter.into(),
            name: name.into(),
            args: Vec::new(),
            python_path: None,
            startup_timeout: Duration::from_secs(120),
            step_timeout: Duration::from_secs(60),
            max_frame_bytes: 64 << 20,
            forward_stderr: false,
        }
    }

    /// Options for a `python:<adapter>:<name>` spec.
    pub fn from_spec(spec: &str) -> Result<Self, EnvError> {
        let (adapter, name) = parse_spec(spec)?;
        Ok(Self::new(&adapter, &name))
    }

    pub fn python(mut self, python: &str) -> Self {
        self.python = python.into();
        self
    }

    pub fn arg(mut self, kv: &str) -> Self {
        self.args.push(kv.into());
        self
    }

    pub fn step_timeout(mut self, t: Duration) -> Self {
        self.step_timeout = t;
        self
    }

    pub fn spec_name(&self) -> String {
        format!("python:{}:{}", self.adapter, self.name)
    }
}

/// Splits `python:<adapter>:<name>` (the name may itself contain `:`).
pub fn parse_spec(spec: &str) -> Result<(String, String), EnvError> {
    let bad = || {
        EnvError::BadArgument(format!(
            "'{spec}' is not a python environment; write python:<adapter>:<name>, e.g. \
             python:pettingzoo:mpe2.simple_spread_v3, python:mamujoco:HalfCheetah-2x3, python:smax:3m"
        ))
    };
    let rest = spec.strip_prefix("python:").ok_or_else(bad)?;
    let (adapter, name) = rest.split_once(':').ok_or_else(bad)?;
    if adapter.is_empty() || name.is_empty() {
        return Err(bad());
    }
    Ok((adapter.to_string(), name.to_string()))
}

/// `"auto"` (or empty): `$MARIE_PYTHON`, else `.venv-bridge/bin/python` in the current directory or
/// in this crate's source tree if it exists, else `python3`. Anything else is returned as is.
pub fn resolve_python(requested: &str) -> String {
    if !requested.is_empty() && requested != "auto" {
        return requested.to_string();
    }
    if let Ok(p) = std::env::var("MARIE_PYTHON") {
        if !p.is_empty() {
            return p;
        }
    }
    for root in [
        PathBuf::from("."),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")),
    ] {
        let p = root.join(VENV_PYTHON);
        if p.exists() {
            return p.to_string_lossy().into_owned();
        }
    }
    DEFAULT_PYTHON.to_string()
}

fn default_python_path() -> PathBuf {
    match std::env::var_os("MARIE_BRIDGE_PATH") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => Path::new(env!("CARGO_MANIFEST_DIR")).join("python"),
    }
}

/// Kills the child when a request outlives its deadline. Polls, so a step costs two atomic stores.
struct Watchdog {
    shared: Arc<WatchShared>,
    thread: Option<JoinHandle<()>>,
}

struct WatchShared {
    base: Instant,
    /// Milliseconds since `base` at which to kill; 0 = disarmed.
    deadline_ms: AtomicU64,
    fired: AtomicBool,
    stop: AtomicBool,
}

impl Watchdog {
    fn start(child: Arc<Mutex<Child>>) -> Self {
        let shared = Arc::new(WatchShared {
            base: Instant::now(),
            deadline_ms: AtomicU64::new(0),
            fired: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("marie-bridge-watchdog".into())
            .spawn(move || {
                while !s.stop.load(Ordering::Acquire) {
                    std::thread::sleep(Duration::from_millis(10));
                    let d = s.deadline_ms.load(Ordering::Acquire);
                    if d != 0 && s.base.elapsed().as_millis() as u64 >= d {
                        s.fired.store(true, Ordering::Release);
                        s.deadline_ms.store(0, Ordering::Release);
                        if let Ok(mut c) = child.lock() {
                            let _ = c.kill();
                        }
                    }
                }
            })
            .expect("spawn watchdog thread");
        Watchdog {
            shared,
            thread: Some(thread),
        }
    }

    fn arm(&self, t: Duration) {
        let ms = self.shared.base.elapsed().as_millis() as u64 + t.as_millis().max(1) as u64;
        self.shared.deadline_ms.store(ms, Ordering::Release);
    }

    fn disarm(&self) {
        self.shared.deadline_ms.store(0, Ordering::Release);
    }

    fn fired(&self) -> bool {
        self.shared.fired.load(Ordering::Acquire)
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Last bytes of the child's stderr.
#[derive(Default)]
struct StderrTail {
    bytes: VecDeque<u8>,
    closed: bool,
}

fn spawn_stderr_reader(
    mut err: impl Read + Send + 'static,
    forward: bool,
) -> (Arc<Mutex<StderrTail>>, JoinHandle<()>) {
    let tail = Arc::new(Mutex::new(StderrTail::default()));
    let t = tail.clone();
    let h = std::thread::Builder::new()
        .name("marie-bridge-stderr".into())
        .spawn(move || {
            let mut buf = [0u8; 4096];
            loop {
                match err.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => {
                        if forward {
                            let _ = std::io::stderr().write_all(&buf[..n]);
                        }
                        let mut g = t.lock().unwrap();
                        g.bytes.extend(&buf[..n]);
                        let extra = g.bytes.len().saturating_sub(STDERR_TAIL_BYTES);
                        g.bytes.drain(..extra);
                    }
                }
            }
            t.lock().unwrap().closed = true;
        })
        .expect("spawn stderr thread");
    (tail, h)
}

enum State {
    NeedsReset,
    Running,
    Dead(String),
}

/// One Python environment in its own process.
pub struct PythonEnv {
    spec: EnvSpec,
    hello: Hello,
    opts: BridgeOptions,
    python: String,
    child: Arc<Mutex<Child>>,
    pid: u32,
    stdin: Option<ChildStdin>,
    stdout: BufReader<ChildStdout>,
    stderr: Arc<Mutex<StderrTail>>,
    stderr_thread: Option<JoinHandle<()>>,
    watchdog: Watchdog,
    sizes: Sizes,
    state: State,
    avail: Vec<f32>,
    wbuf: Vec<u8>,
    rbuf: Vec<u8>,
}

/// A started process whose handshake has not been read yet (lets many processes import in parallel).
pub struct PendingEnv {
    env: PythonEnv,
}

impl PythonEnv {
    /// Starts the process and waits for its handshake.
    pub fn spawn(opts: &BridgeOptions) -> Result<PythonEnv, EnvError> {
        Self::start(opts)?.finish()
    }

    /// Starts `n` processes at once, then reads their handshakes (startup costs overlap).
    pub fn spawn_many(opts: &BridgeOptions, n: usize) -> Result<Vec<PythonEnv>, EnvError> {
        let pending = (0..n)
            .map(|_| Self::start(opts))
            .collect::<Result<Vec<_>, _>>()?;
        pending.into_iter().map(PendingEnv::finish).collect()
    }

    /// Starts the process without waiting for the handshake.
    pub fn start(opts: &BridgeOptions) -> Result<PendingEnv, EnvError> {
        let python = resolve_python(&opts.python);
        let pypath = opts.python_path.clone().unwrap_or_else(default_python_path);
        let mut joined = pypath.clone().into_os_string();
        if let Some(old) = std::env::var_os("PYTHONPATH").filter(|p| !p.is_empty()) {
            joined.push(":");
            joined.push(old);
        }
        let mut cmd = Command::new(&python);
        cmd.arg("-m")
            .arg("marie_bridge")
            .arg("--adapter")
            .arg(&opts.adapter)
            .arg("--name")
            .arg(&opts.name)
            .arg("--protocol")
            .arg(protocol::VERSION.to_string());
        for a in &opts.args {
            cmd.arg("--arg").arg(a);
        }
        cmd.env("PYTHONPATH", joined)
            .env("PYTHONUNBUFFERED", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(|e| {
            EnvError::Bridge(format!(
                "cannot start Python interpreter '{python}': {e}. Pass --python /path/to/python (or set \
                 MARIE_PYTHON); `bash python/install.sh <adapter>` creates .venv-bridge with the packages"
            ))
        })?;
        let pid = child.id();
        let stdin = child.stdin.take();
        let stdout = BufReader::with_capacity(1 << 16, child.stdout.take().expect("piped stdout"));
        let (stderr, stderr_thread) = spawn_stderr_reader(
            child.stderr.take().expect("piped stderr"),
            opts.forward_stderr,
        );
        let child = Arc::new(Mutex::new(child));
        let watchdog = Watchdog::start(child.clone());
        watchdog.arm(opts.startup_timeout);
        let placeholder = EnvSpec {
            name: opts.spec_name(),
            n_agents: 0,
            obs_dim: 0,
            state_dim: 0,
            n_actions: 0,
            action_dims: 0,
            episode_limit: 0,
            action_space: crate::env::ActionSpace::Discrete,
        };
        let hello = Hello {
            protocol: 0,
            adapter: opts.adapter.clone(),
            name: opts.name.clone(),
            n_agents: 0,
            obs_dim: 0,
            state_dim: 0,
            n_actions: 0,
            action_dims: 0,
            episode_limit: 0,
            action_space: protocol::WireActionSpace::Discrete,
            agents: vec![],
            obs_dims: vec![],
            agent_action_dims: vec![],
            python: String::new(),
            numpy: String::new(),
        };
        Ok(PendingEnv {
            env: PythonEnv {
                spec: placeholder,
                hello,
                opts: opts.clone(),
                python,
                child,
                pid,
                stdin,
                stdout,
                stderr,
                stderr_thread: Some(stderr_thread),
                watchdog,
                sizes: Sizes {
                    obs: 0,
                    state: 0,
                    avail: 0,
                },
                state: State::Dead("handshake not read yet".into()),
                avail: Vec::new(),
                wbuf: Vec::new(),
                rbuf: Vec::new(),
            },
        })
    }

    /// The handshake as Python sent it (agent names, unpadded sizes, versions).
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// Process id of the Python child.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// The interpreter actually run.
    pub fn python(&self) -> &str {
        &self.python
    }

    /// The last lines the child wrote to stderr.
    pub fn stderr_tail(&self) -> String {
        let g = self.stderr.lock().unwrap();
        let (a, b) = g.bytes.as_slices();
        let mut v = a.to_vec();
        v.extend_from_slice(b);
        String::from_utf8_lossy(&v).into_owned()
    }

    fn stderr_section(&self) -> String {
        // Give the stderr thread a moment to drain what a dying process wrote.
        let until = Instant::now() + Duration::from_millis(300);
        while Instant::now() < until && !self.stderr.lock().unwrap().closed {
            std::thread::sleep(Duration::from_millis(5));
        }
        let t = self.stderr_tail();
        let t = t.trim_end();
        if t.is_empty() {
            String::new()
        } else {
            let lines: Vec<&str> = t.lines().collect();
            let keep = &lines[lines.len().saturating_sub(40)..];
            format!("\n--- python stderr (last lines) ---\n{}", keep.join("\n"))
        }
    }

    fn kill(&mut self) {
        if let Ok(mut c) = self.child.lock() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    fn exit_status(&self) -> String {
        let until = Instant::now() + Duration::from_secs(2);
        loop {
            let st: Option<ExitStatus> = self
                .child
                .lock()
                .ok()
                .and_then(|mut c| c.try_wait().ok().flatten());
            if let Some(st) = st {
                return describe_status(st);
            }
            if Instant::now() >= until {
                return "still running but closed its protocol stream".into();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn fail(&mut self, e: EnvError) -> EnvError {
        self.state = State::Dead(e.to_string());
        self.kill();
        e
    }

    fn send(&mut self, kind: u8, payload: &[u8], what: &str) -> Result<(), EnvError> {
        if let State::Dead(why) = &self.state {
            return Err(EnvError::Bridge(format!(
                "the Python process is gone (earlier: {why}); spawn a new env"
            )));
        }
        self.wbuf.clear();
        protocol::encode_frame(kind, payload, &mut self.wbuf);
        self.watchdog.arm(self.opts.step_timeout);
        let stdin = self.stdin.as_mut().expect("stdin open while alive");
        if let Err(e) = stdin.write_all(&self.wbuf).and_then(|_| stdin.flush()) {
            self.watchdog.disarm();
            let err = if self.watchdog.fired() {
                self.timeout_error(what)
            } else {
                EnvError::ProcessDied {
                    what: format!("{what} (write failed: {e})"),
                    status: self.exit_status(),
                    stderr: self.stderr_section(),
                }
            };
            return Err(self.fail(err));
        }
        Ok(())
    }

    fn timeout_error(&self, what: &str) -> EnvError {
        let secs = if matches!(self.state, State::Dead(_)) && self.hello.protocol == 0 {
            self.opts.startup_timeout
        } else {
            self.opts.step_timeout
        };
        EnvError::Timeout {
            what: what.to_string(),
            secs: secs.as_secs_f64(),
            stderr: self.stderr_section(),
        }
    }

    /// Reads one reply frame (its payload lands in `self.rbuf`); ERROR frames become errors.
    fn recv(&mut self, what: &str) -> Result<u8, EnvError> {
        let r = protocol::read_frame(&mut self.stdout, self.opts.max_frame_bytes, &mut self.rbuf);
        self.watchdog.disarm();
        let kind = match r {
            Ok(k) => k,
            Err(ReadError::Malformed(m)) => {
                let e = EnvError::MalformedFrame(format!(
                    "{m} (while {what}){}",
                    self.stderr_section()
                ));
                return Err(self.fail(e));
            }
            Err(ReadError::Eof) | Err(ReadError::Io(_)) => {
                let e = if self.watchdog.fired() {
                    self.timeout_error(what)
                } else {
                    let mut stderr = self.stderr_section();
                    if stderr.contains("No module named marie_bridge") {
                        stderr.push_str(&format!(
                            "\nhint: the marie_bridge package is looked up in {} (set MARIE_BRIDGE_PATH to the \
                             repository's python/ folder)",
                            self.opts.python_path.clone().unwrap_or_else(default_python_path).display()
                        ));
                    }
                    EnvError::ProcessDied {
                        what: what.to_string(),
                        status: self.exit_status(),
                        stderr,
                    }
                };
                return Err(self.fail(e));
            }
        };
        if kind == protocol::ERROR {
            let msg: ErrorMsg = match serde_json::from_slice(&self.rbuf) {
                Ok(m) => m,
                Err(e) => {
                    return Err(self.fail(EnvError::MalformedFrame(format!(
                        "ERROR frame is not valid JSON: {e}"
                    ))))
                }
            };
            return Err(match (msg.kind.as_str(), msg.pip_command) {
                ("MissingPackage", Some(pip_command)) => EnvError::MissingPackage {
                    module: msg.module.unwrap_or_default(),
                    pip_command,
                    message: msg.message,
                },
                _ => EnvError::PythonException {
                    kind: msg.kind,
                    message: msg.message,
                    traceback: msg.traceback,
                },
            });
        }
        Ok(kind)
    }

    fn check_hello(&mut self) -> Result<(), EnvError> {
        let kind = match self.recv("starting (waiting for the handshake)") {
            Ok(k) => k,
            Err(e) => return Err(self.fail(e)),
        };
        let bad = |m: String| EnvError::MalformedFrame(format!("handshake: {m}"));
        if kind != protocol::HELLO {
            return Err(self.fail(bad(format!("expected HELLO, got frame type 0x{kind:02x}"))));
        }
        let h: Hello = match serde_json::from_slice(&self.rbuf) {
            Ok(h) => h,
            Err(e) => return Err(self.fail(bad(format!("not valid JSON: {e}")))),
        };
        let problem = if h.protocol != protocol::VERSION as u32 {
            Some(format!(
                "protocol {} but this side speaks {}",
                h.protocol,
                protocol::VERSION
            ))
        } else if h.n_agents == 0 || h.n_actions == 0 || h.action_dims == 0 || h.obs_dim == 0 {
            Some(format!(
                "zero size (n_agents {}, obs_dim {}, n_actions {}, action_dims {})",
                h.n_agents, h.obs_dim, h.n_actions, h.action_dims
            ))
        } else if h.agents.len() != h.n_agents
            || h.obs_dims.len() != h.n_agents
            || h.agent_action_dims.len() != h.n_agents
        {
            Some("per-agent lists do not have n_agents entries".into())
        } else if h.obs_dims.iter().any(|&d| d > h.obs_dim)
            || h.agent_action_dims.iter().any(|&d| d > h.action_dims)
        {
            Some("a per-agent size exceeds the padded size".into())
        } else {
            match &h.action_space {
                protocol::WireActionSpace::BinnedContinuous { low, high } => {
                    let ok_len = |n: usize| n == h.action_dims || n == h.n_agents * h.action_dims;
                    if !ok_len(low.len()) || low.len() != high.len() {
                        Some(format!(
                            "binned bounds of {}/{} entries for action_dims {}",
                            low.len(),
                            high.len(),
                            h.action_dims
                        ))
                    } else if low
                        .iter()
                        .zip(high)
                        .any(|(l, u)| !(l.is_finite() && u.is_finite() && l < u))
                    {
                        Some("binned bounds must be finite with low < high".into())
                    } else if h.n_actions < 2 {
                        Some("binned actions need at least 2 bins".into())
                    } else {
                        None
                    }
                }
                protocol::WireActionSpace::Discrete => None,
            }
        };
        let sizes = Sizes {
            obs: h.n_agents.saturating_mul(h.obs_dim),
            state: h.state_dim,
            avail: h.n_agents.saturating_mul(h.n_actions),
        };
        let problem = problem.or_else(|| {
            let need = sizes
                .observation_bytes()
                .saturating_add(protocol::STEP_HEAD_LEN);
            (need > self.opts.max_frame_bytes).then(|| {
                format!(
                    "a step result needs {need} bytes, over the frame limit {}",
                    self.opts.max_frame_bytes
                )
            })
        });
        if let Some(p) = problem {
            return Err(self.fail(bad(p)));
        }
        self.spec = EnvSpec {
            name: self.opts.spec_name(),
            n_agents: h.n_agents,
            obs_dim: h.obs_dim,
            state_dim: h.state_dim,
            n_actions: h.n_actions,
            action_dims: h.action_dims,
            episode_limit: h.episode_limit,
            action_space: h.action_space.clone().into(),
        };
        self.sizes = sizes;
        self.hello = h;
        self.state = State::NeedsReset;
        Ok(())
    }

    /// Sends a reset without waiting (see [`PythonEnvPool`]).
    pub fn send_reset(&mut self, seed: u64) -> Result<(), EnvError> {
        self.send(protocol::RESET, &seed.to_le_bytes(), "resetting")
    }

    pub fn recv_reset(&mut self) -> Result<Observation, EnvError> {
        let kind = self.recv("resetting")?;
        if kind != protocol::OBSERVATION {
            return Err(self.fail(EnvError::MalformedFrame(format!(
                "reply to RESET has type 0x{kind:02x}"
            ))));
        }
        let mut obs = Observation::default();
        if let Err(m) = protocol::decode_observation(&self.rbuf, self.sizes, &mut obs) {
            return Err(self.fail(EnvError::MalformedFrame(m)));
        }
        self.avail.clone_from(&obs.avail_actions);
        self.state = State::Running;
        Ok(obs)
    }

    /// Validates and sends a step without waiting (see [`PythonEnvPool`]).
    pub fn send_step(&mut self, actions: &[u32]) -> Result<(), EnvError> {
        match self.state {
            State::NeedsReset => return Err(EnvError::NeedsReset),
            State::Running | State::Dead(_) => {}
        }
        if matches!(self.state, State::Running) {
            validate_actions(&self.spec, &self.avail, actions)?;
        }
        // Tokens go out as raw u32s: the wire is little-endian, and so is every host we build for.
        self.send(protocol::STEP, bytemuck::cast_slice(actions), "stepping")
    }

    pub fn recv_step(&mut self) -> Result<Step, EnvError> {
        let kind = match self.recv("stepping") {
            Ok(k) => k,
            Err(e) => {
                if matches!(self.state, State::Running) {
                    self.state = State::NeedsReset; // env state after a Python exception is unknown
                }
                return Err(e);
            }
        };
        if kind != protocol::STEP_RESULT {
            return Err(self.fail(EnvError::MalformedFrame(format!(
                "reply to STEP has type 0x{kind:02x}"
            ))));
        }
        let step = match protocol::decode_step(&self.rbuf, self.sizes) {
            Ok(s) => s,
            Err(m) => return Err(self.fail(EnvError::MalformedFrame(m))),
        };
        self.avail.clone_from(&step.observation.avail_actions);
        if step.terminated || step.truncated {
            self.state = State::NeedsReset;
        }
        Ok(step)
    }

    /// Asks the process to exit and waits up to one second before killing it.
    pub fn close(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if !matches!(self.state, State::Dead(_)) || self.hello.protocol != 0 {
            self.wbuf.clear();
            protocol::encode_frame(protocol::CLOSE, &[], &mut self.wbuf);
            if let Some(s) = self.stdin.as_mut() {
                let _ = s.write_all(&self.wbuf);
            }
        }
        self.stdin = None; // EOF makes the server exit too
        let until = Instant::now() + Duration::from_secs(1);
        loop {
            let done = self
                .child
                .lock()
                .map(|mut c| c.try_wait().ok().flatten().is_some())
                .unwrap_or(true);
            if done || Instant::now() >= until {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        self.kill();
        self.state = State::Dead("closed".into());
        if let Some(t) = self.stderr_thread.take() {
            let _ = t.join();
        }
    }
}

impl PendingEnv {
    /// Reads the handshake.
    pub fn finish(mut self) -> Result<PythonEnv, EnvError> {
        self.env.check_hello()?;
        Ok(self.env)
    }
}

impl Drop for PythonEnv {
    fn drop(&mut self) {
        if self.stderr_thread.is_some() {
            self.shutdown();
        }
    }
}

fn describe_status(st: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = st.signal() {
            let name = match sig {
                9 => " (SIGKILL)",
                15 => " (SIGTERM)",
                11 => " (SIGSEGV)",
                6 => " (SIGABRT)",
                _ => "",
            };
            return format!("killed by signal {sig}{name}");
        }
    }
    match st.code() {
        Some(c) => format!("exited with code {c}"),
        None => format!("{st}"),
    }
}

impl MultiAgentEnv for PythonEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        self.send_reset(seed)?;
        self.recv_reset()
    }

    fn step(&mut self, actions: &[u32]) -> Result<Step, EnvError> {
        self.send_step(actions)?;
        self.recv_step()
    }
}

/// Many bridge processes stepped together: requests go out to every process before any answer is read,
/// so the Python envs run in parallel.
pub struct PythonEnvPool {
    pub envs: Vec<PythonEnv>,
}

impl PythonEnvPool {
    pub fn spawn(opts: &BridgeOptions, n: usize) -> Result<Self, EnvError> {
        Ok(PythonEnvPool {
            envs: PythonEnv::spawn_many(opts, n)?,
        })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn spec(&self) -> &EnvSpec {
        self.envs[0].spec()
    }

    /// `seeds[i]` for env `i`.
    pub fn reset_all(&mut self, seeds: &[u64]) -> Result<Vec<Observation>, EnvError> {
        assert_eq!(seeds.len(), self.envs.len());
        for (e, &s) in self.envs.iter_mut().zip(seeds) {
            e.send_reset(s)?;
        }
        self.envs.iter_mut().map(|e| e.recv_reset()).collect()
    }

    /// `actions` holds every env's tokens back to back.
    pub fn step_all(&mut self, actions: &[u32]) -> Result<Vec<Step>, EnvError> {
        let per = self.spec().n_agents * self.spec().action_dims;
        assert_eq!(actions.len(), per * self.envs.len());
        for (e, a) in self.envs.iter_mut().zip(actions.chunks(per)) {
            e.send_step(a)?;
        }
        self.envs.iter_mut().map(|e| e.recv_step()).collect()
    }
}
