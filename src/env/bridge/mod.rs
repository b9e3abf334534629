//! The Python environment bridge: a [`MultiAgentEnv`] served by `python -m marie_bridge` in a child
//! process, over a framed binary protocol on its stdin/stdout (see [`protocol`] and `docs/bridge.md`).
//!
//! Environment specs read `python:<adapter>:<name>`:
//! `python:pettingzoo:mpe2.simple_spread_v3`, `python:mamujoco:HalfCheetah-2x3`, `python:smax:3m`,
//! `python:smac:3m`, and `python:test:<mode>` (the bridge's own test env).
//!
//! One process may serve several copies of the environment ([`PythonEnvPool`] with
//! [`BridgeOptions::envs_per_process`]): a reset or step for all of them is one frame each way, which
//! makes the pipe round trip (~10-12 us of CPU) cheap per env step for fast environments.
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
    /// this crate's source tree if it is there, else the interpreter's installed `marie_bridge`.
    pub python_path: Option<PathBuf>,
    /// Limit for the process to start and send its handshake (imports of mujoco/jax take seconds).
    pub startup_timeout: Duration,
    /// Limit for every reset and step answer.
    pub step_timeout: Duration,
    /// Largest frame accepted from Python.
    pub max_frame_bytes: usize,
    /// Copy the child's stderr to ours as it comes (it is always kept, last 16 KiB, for error messages).
    pub forward_stderr: bool,
    /// Copies of the environment one process serves in a [`PythonEnvPool`] (each request carries all of
    /// them in one frame); [`PythonEnv`] always has one.
    pub envs_per_process: usize,
    /// Extra environment variables for the child (e.g. `SC2PATH`).
    pub env_vars: Vec<(String, String)>,
    /// Ask for the global state with every observation (default). `false` starts the process with
    /// `--no-state`: it neither computes nor sends the state, `Observation::state` is empty and
    /// `EnvSpec::state_dim` is 0. The MARIE trainer does not use the state (critics see observations).
    pub global_state: bool,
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
            envs_per_process: 1,
            env_vars: Vec::new(),
            global_state: true,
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

    pub fn envs_per_process(mut self, m: usize) -> Self {
        self.envs_per_process = m;
        self
    }

    pub fn global_state(mut self, on: bool) -> Self {
        self.global_state = on;
        self
    }

    pub fn env_var(mut self, key: &str, value: &str) -> Self {
        self.env_vars.push((key.into(), value.into()));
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

/// Where `marie_bridge` is put on `PYTHONPATH`: `$MARIE_BRIDGE_PATH`, else this crate's `python/` while the
/// source tree is there (it matches this binary's protocol). `None`: the interpreter's own installed
/// `marie_bridge` (`pip install "python/marie_bridge[ADAPTER]"` into any environment) serves.
fn default_python_path() -> Option<PathBuf> {
    match std::env::var_os("MARIE_BRIDGE_PATH") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => {
            let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("python");
            source.join("marie_bridge").is_dir().then_some(source)
        }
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

/// One `python -m marie_bridge` process serving `n_envs` copies of the environment. [`PythonEnv`] is one
/// such process with one copy; [`PythonEnvPool`] drives several, each stepping its copies per frame.
struct BridgeProcess {
    opts: BridgeOptions,
    python: String,
    child: Arc<Mutex<Child>>,
    pid: u32,
    stdin: Option<ChildStdin>,
    stdout: BufReader<ChildStdout>,
    stderr: Arc<Mutex<StderrTail>>,
    stderr_thread: Option<JoinHandle<()>>,
    watchdog: Watchdog,
    /// Copies asked for on the command line; the handshake must say the same.
    n_envs: usize,
    /// Index of this process's copy 0 in its pool (errors name pool indices); `None` for a lone env.
    first_env: Option<usize>,
    /// `None` until the handshake is read.
    hello: Option<Hello>,
    spec: EnvSpec,
    sizes: Sizes,
    /// Why the process is unusable (it has been killed), if it is.
    dead: Option<String>,
    /// Per copy: an episode is running (else it needs a reset).
    running: Vec<bool>,
    /// Per copy: steps of its current episode (errors about a step name it).
    episode_steps: Vec<u64>,
    avail: Vec<Vec<f32>>,
    /// Copies named by the request in flight.
    pending: Vec<u32>,
    wbuf: Vec<u8>,
    rbuf: Vec<u8>,
}

impl BridgeProcess {
    /// Starts the process without waiting for its handshake (many processes then import in parallel).
    fn start(
        opts: &BridgeOptions,
        n_envs: usize,
        first_env: Option<usize>,
    ) -> Result<BridgeProcess, EnvError> {
        let python = resolve_python(&opts.python);
        let pypath = opts.python_path.clone().or_else(default_python_path);
        let old_path = std::env::var_os("PYTHONPATH").filter(|p| !p.is_empty());
        let joined = match (pypath, old_path) {
            (Some(p), Some(old)) => {
                let mut j = p.into_os_string();
                j.push(":");
                j.push(old);
                Some(j)
            }
            (p, old) => p.map(PathBuf::into_os_string).or(old),
        };
        let mut cmd = Command::new(&python);
        cmd.arg("-m")
            .arg("marie_bridge")
            .arg("--adapter")
            .arg(&opts.adapter)
            .arg("--name")
            .arg(&opts.name)
            .arg("--envs")
            .arg(n_envs.to_string())
            .arg("--protocol")
            .arg(protocol::VERSION.to_string());
        if !opts.global_state {
            cmd.arg("--no-state");
        }
        for a in &opts.args {
            cmd.arg("--arg").arg(a);
        }
        if let Some(joined) = joined {
            cmd.env("PYTHONPATH", joined);
        }
        cmd.envs(opts.env_vars.iter().map(|(k, v)| (k, v)))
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
        Ok(BridgeProcess {
            spec: EnvSpec {
                name: opts.spec_name(),
                n_agents: 0,
                obs_dim: 0,
                state_dim: 0,
                n_actions: 0,
                action_dims: 0,
                episode_limit: 0,
                action_space: crate::env::ActionSpace::Discrete,
            },
            opts: opts.clone(),
            python,
            child,
            pid,
            stdin,
            stdout,
            stderr,
            stderr_thread: Some(stderr_thread),
            watchdog,
            n_envs,
            first_env,
            hello: None,
            sizes: Sizes {
                obs: 0,
                state: 0,
                avail: 0,
                sends_avail: true,
            },
            dead: None,
            running: vec![false; n_envs],
            episode_steps: vec![0; n_envs],
            avail: vec![Vec::new(); n_envs],
            pending: Vec::new(),
            wbuf: Vec::new(),
            rbuf: Vec::new(),
        })
    }

    fn stderr_tail(&self) -> String {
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
        self.dead = Some(e.to_string());
        self.running.iter_mut().for_each(|r| *r = false);
        self.kill();
        e
    }

    /// A NaN or infinity from Python would poison every later gradient, so it stops the process: the
    /// error names the env (its pool index) and the step.
    fn non_finite_error(&mut self, local: u32, what: &str, at: &str) -> EnvError {
        let env = match self.first_env {
            Some(f) => format!(
                "{} (env {} of the pool)",
                self.spec.name,
                f + local as usize
            ),
            None => self.spec.name.clone(),
        };
        self.fail(EnvError::Bridge(format!(
            "{env} returned {what} at {at}; fix the environment (a Python env must return finite \
             observations, states and rewards)"
        )))
    }

    fn malformed(&mut self, m: String) -> EnvError {
        self.fail(EnvError::MalformedFrame(m))
    }

    fn check_alive(&self) -> Result<(), EnvError> {
        match &self.dead {
            Some(why) => Err(EnvError::Bridge(format!(
                "the Python process is gone (earlier: {why}); spawn a new env"
            ))),
            None => Ok(()),
        }
    }

    /// Writes the frame in `self.wbuf` (one write) and arms the watchdog.
    fn send(&mut self, what: &str) -> Result<(), EnvError> {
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
        let secs = if self.hello.is_none() {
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
                let m = format!("{m} (while {what}){}", self.stderr_section());
                return Err(self.malformed(m));
            }
            Err(ReadError::Eof) | Err(ReadError::Io(_)) => {
                let e = if self.watchdog.fired() {
                    self.timeout_error(what)
                } else {
                    let mut stderr = self.stderr_section();
                    if stderr.contains("No module named marie_bridge") {
                        let looked =
                            match self.opts.python_path.clone().or_else(default_python_path) {
                                Some(p) => format!("in {} and ", p.display()),
                                None => String::new(),
                            };
                        stderr.push_str(&format!(
                            "\nhint: marie_bridge was looked up {looked}in {}'s installed packages; install it \
                             there (`{} -m pip install \"<repository>/python/marie_bridge[ADAPTER]\"`) or set \
                             MARIE_BRIDGE_PATH to the repository's python/ folder",
                            self.python, self.python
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
                Err(e) => return Err(self.malformed(format!("ERROR frame is not valid JSON: {e}"))),
            };
            return Err(match msg.kind.as_str() {
                "MissingPackage" => EnvError::MissingPackage {
                    module: msg.module.unwrap_or_default(),
                    pip_command: msg.pip_command.unwrap_or_default(),
                    message: msg.message,
                },
                _ => EnvError::PythonException {
                    env: msg.env.and_then(|j| self.first_env.map(|f| f + j)),
                    kind: msg.kind,
                    message: msg.message,
                    traceback: msg.traceback,
                },
            });
        }
        Ok(kind)
    }

    /// Reads and checks the handshake.
    fn finish_handshake(&mut self) -> Result<(), EnvError> {
        let kind = self.recv("starting (waiting for the handshake)");
        let kind = kind.map_err(|e| self.fail(e))?;
        let bad = |m: String| format!("handshake: {m}");
        if kind != protocol::HELLO {
            return Err(self.malformed(bad(format!("expected HELLO, got frame type 0x{kind:02x}"))));
        }
        let h: Hello = match serde_json::from_slice(&self.rbuf) {
            Ok(h) => h,
            Err(e) => return Err(self.malformed(bad(format!("not valid JSON: {e}")))),
        };
        let sizes = Sizes {
            obs: h.n_agents.saturating_mul(h.obs_dim),
            state: if h.sends_state { h.state_dim } else { 0 },
            avail: h.n_agents.saturating_mul(h.n_actions),
            sends_avail: h.sends_avail,
        };
        if let Some(p) = handshake_problem(&h, &self.opts, self.n_envs, sizes) {
            return Err(self.malformed(bad(p)));
        }
        self.spec = EnvSpec {
            name: self.opts.spec_name(),
            n_agents: h.n_agents,
            obs_dim: h.obs_dim,
            state_dim: sizes.state,
            n_actions: h.n_actions,
            action_dims: h.action_dims,
            episode_limit: h.episode_limit,
            action_space: h.action_space.clone().into(),
        };
        self.sizes = sizes;
        self.hello = Some(h);
        Ok(())
    }

    /// Sends RESET for copies `envs` (distinct, below `n_envs`) with `seeds`.
    fn send_reset(&mut self, envs: &[u32], seeds: &[u64]) -> Result<(), EnvError> {
        self.check_alive()?;
        self.wbuf.clear();
        protocol::encode_request(
            protocol::RESET,
            envs,
            bytemuck::cast_slice(seeds),
            &mut self.wbuf,
        );
        self.pending.clear();
        self.pending.extend_from_slice(envs);
        self.send("resetting")
    }

    fn recv_reset(&mut self) -> Result<Vec<Observation>, EnvError> {
        let pending = std::mem::take(&mut self.pending);
        for &e in &pending {
            self.running[e as usize] = false;
        }
        let kind = self.recv("resetting")?;
        if kind != protocol::OBSERVATIONS {
            return Err(self.malformed(format!("reply to RESET has type 0x{kind:02x}")));
        }
        let blocks =
            protocol::reply_blocks(&self.rbuf, pending.len(), self.sizes.observation_bytes())
                .and_then(|blocks| {
                    blocks
                        .into_iter()
                        .map(|b| {
                            let mut obs = Observation::default();
                            protocol::decode_observation(b, self.sizes, &mut obs).map(|_| obs)
                        })
                        .collect::<Result<Vec<_>, _>>()
                });
        let obs = blocks.map_err(|m| self.malformed(m))?;
        for (&e, o) in pending.iter().zip(&obs) {
            self.episode_steps[e as usize] = 0;
            if let Some(what) = non_finite(o, None) {
                return Err(self.non_finite_error(e, &what, "reset"));
            }
        }
        for (&e, o) in pending.iter().zip(&obs) {
            self.avail[e as usize].clone_from(&o.avail_actions);
            self.running[e as usize] = true;
        }
        self.pending = pending;
        Ok(obs)
    }

    /// Validates every copy's tokens (`actions`: `envs.len()` blocks back to back), then sends one STEP.
    fn send_step(&mut self, envs: &[u32], actions: &[u32]) -> Result<(), EnvError> {
        self.check_step(envs, actions)?;
        self.check_alive()?;
        self.wbuf.clear();
        // Tokens go out as raw u32s: the wire is little-endian, and so is every host we build for.
        protocol::encode_request(
            protocol::STEP,
            envs,
            bytemuck::cast_slice(actions),
            &mut self.wbuf,
        );
        self.pending.clear();
        self.pending.extend_from_slice(envs);
        self.send("stepping")
    }

    /// Refuses a step before anything is sent: a copy without a running episode, a wrong token count,
    /// an out-of-range or unavailable action.
    fn check_step(&self, envs: &[u32], actions: &[u32]) -> Result<(), EnvError> {
        let per = self.spec.n_agents * self.spec.action_dims;
        if envs.iter().any(|&e| !self.running[e as usize]) {
            return Err(EnvError::NeedsReset);
        }
        if actions.len() != per * envs.len() {
            return Err(EnvError::WrongActionCount {
                expected: per * envs.len(),
                got: actions.len(),
                n_agents: self.spec.n_agents,
                action_dims: self.spec.action_dims,
            });
        }
        for (&e, mine) in envs.iter().zip(actions.chunks_exact(per)) {
            validate_actions(&self.spec, &self.avail[e as usize], mine)?;
        }
        Ok(())
    }

    fn recv_step(&mut self) -> Result<Vec<Step>, EnvError> {
        let pending = std::mem::take(&mut self.pending);
        // Until the answer is in, the copies' states are unknown (a Python exception leaves them so).
        for &e in &pending {
            self.running[e as usize] = false;
        }
        let kind = self.recv("stepping")?;
        if kind != protocol::STEP_RESULTS {
            return Err(self.malformed(format!("reply to STEP has type 0x{kind:02x}")));
        }
        let block = protocol::STEP_HEAD_LEN + self.sizes.observation_bytes();
        let steps = protocol::reply_blocks(&self.rbuf, pending.len(), block).and_then(|blocks| {
            blocks
                .into_iter()
                .map(|b| protocol::decode_step(b, self.sizes))
                .collect::<Result<Vec<_>, _>>()
        });
        let steps = steps.map_err(|m| self.malformed(m))?;
        for (&e, st) in pending.iter().zip(&steps) {
            self.episode_steps[e as usize] += 1;
            if let Some(what) = non_finite(&st.observation, Some(st.reward)) {
                let at = format!("step {} of its episode", self.episode_steps[e as usize]);
                return Err(self.non_finite_error(e, &what, &at));
            }
        }
        for (&e, st) in pending.iter().zip(&steps) {
            self.avail[e as usize].clone_from(&st.observation.avail_actions);
            self.running[e as usize] = !(st.terminated || st.truncated);
        }
        self.pending = pending;
        Ok(steps)
    }

    /// Asks the process to exit and waits up to one second before killing it.
    fn shutdown(&mut self) {
        if self.stderr_thread.is_none() {
            return;
        }
        if self.dead.is_none() {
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
        self.dead = Some("closed".into());
        if let Some(t) = self.stderr_thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for BridgeProcess {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The first non-finite value of an observation (or reward), described, if there is one.
fn non_finite(o: &Observation, reward: Option<f32>) -> Option<String> {
    if let Some(r) = reward.filter(|r| !r.is_finite()) {
        return Some(format!("reward {r}"));
    }
    for (what, v) in [("observation", &o.obs), ("state", &o.state)] {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Some(format!("{what} value {} at index {i}", v[i]));
        }
    }
    None
}

/// What is wrong with a handshake, if anything.
fn handshake_problem(
    h: &Hello,
    opts: &BridgeOptions,
    n_envs: usize,
    sizes: Sizes,
) -> Option<String> {
    let max_frame = opts.max_frame_bytes;
    if h.protocol != protocol::VERSION as u32 {
        return Some(format!(
            "protocol {} but this side speaks {}",
            h.protocol,
            protocol::VERSION
        ));
    }
    if h.sends_state != opts.global_state {
        let asked = if opts.global_state {
            "asked for (--no-state not given)"
        } else {
            "not asked for (--no-state given)"
        };
        return Some(format!(
            "the process says sends_state {}, but the state was {asked}",
            h.sends_state
        ));
    }
    if !h.sends_avail && h.action_space == protocol::WireActionSpace::Discrete {
        return Some(
            "the process says sends_avail false for discrete actions, whose masks can vary; \
             only binned continuous actions (every bin always available) may leave masks out"
                .into(),
        );
    }
    if h.n_envs != n_envs {
        return Some(format!(
            "the process says it serves {} envs, {n_envs} were asked for",
            h.n_envs
        ));
    }
    if h.n_agents == 0 || h.n_actions == 0 || h.action_dims == 0 || h.obs_dim == 0 {
        return Some(format!(
            "zero size (n_agents {}, obs_dim {}, n_actions {}, action_dims {})",
            h.n_agents, h.obs_dim, h.n_actions, h.action_dims
        ));
    }
    if h.agents.len() != h.n_agents
        || h.obs_dims.len() != h.n_agents
        || h.agent_action_dims.len() != h.n_agents
    {
        return Some("per-agent lists do not have n_agents entries".into());
    }
    if h.obs_dims.iter().any(|&d| d > h.obs_dim)
        || h.agent_action_dims.iter().any(|&d| d > h.action_dims)
    {
        return Some("a per-agent size exceeds the padded size".into());
    }
    if let protocol::WireActionSpace::BinnedContinuous { low, high } = &h.action_space {
        let ok_len = |n: usize| n == h.action_dims || n == h.n_agents * h.action_dims;
        if !ok_len(low.len()) || low.len() != high.len() {
            return Some(format!(
                "binned bounds of {}/{} entries for action_dims {}",
                low.len(),
                high.len(),
                h.action_dims
            ));
        }
        if low
            .iter()
            .zip(high)
            .any(|(l, u)| !(l.is_finite() && u.is_finite() && l < u))
        {
            return Some("binned bounds must be finite with low < high".into());
        }
        if h.n_actions < 2 {
            return Some("binned actions need at least 2 bins".into());
        }
    }
    let reply = sizes
        .observation_bytes()
        .saturating_add(protocol::STEP_HEAD_LEN)
        .saturating_mul(n_envs)
        .saturating_add(4);
    if reply > max_frame {
        return Some(format!(
            "a step result for {n_envs} envs needs {reply} bytes, over the frame limit {max_frame}; \
             serve fewer envs per process or raise max_frame_bytes"
        ));
    }
    let request = protocol::request_len(n_envs, 4 * h.n_agents * h.action_dims);
    if request > protocol::MAX_REQUEST_BYTES {
        return Some(format!(
            "a step request for {n_envs} envs needs {request} bytes, over the Python side's limit {}; \
             serve fewer envs per process",
            protocol::MAX_REQUEST_BYTES
        ));
    }
    None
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

/// One Python environment in its own process.
pub struct PythonEnv {
    process: BridgeProcess,
}

impl PythonEnv {
    /// Starts the process and waits for its handshake.
    pub fn spawn(opts: &BridgeOptions) -> Result<PythonEnv, EnvError> {
        let mut process = BridgeProcess::start(opts, 1, None)?;
        process.finish_handshake()?;
        Ok(PythonEnv { process })
    }

    /// The handshake as Python sent it (agent names, unpadded sizes, versions).
    pub fn hello(&self) -> &Hello {
        self.process
            .hello
            .as_ref()
            .expect("handshake read at spawn")
    }

    /// Process id of the Python child.
    pub fn pid(&self) -> u32 {
        self.process.pid
    }

    /// The interpreter actually run.
    pub fn python(&self) -> &str {
        &self.process.python
    }

    /// The last lines the child wrote to stderr.
    pub fn stderr_tail(&self) -> String {
        self.process.stderr_tail()
    }

    /// Asks the process to exit and waits up to one second before killing it.
    pub fn close(mut self) {
        self.process.shutdown();
    }
}

impl MultiAgentEnv for PythonEnv {
    fn spec(&self) -> &EnvSpec {
        &self.process.spec
    }

    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        self.process.send_reset(&[0], &[seed])?;
        Ok(self.process.recv_reset()?.remove(0))
    }

    fn step(&mut self, actions: &[u32]) -> Result<Step, EnvError> {
        self.process.send_step(&[0], actions)?;
        Ok(self.process.recv_step()?.remove(0))
    }
}

/// `n` copies of one Python environment in `ceil(n / envs_per_process)` processes (the last may serve fewer).
/// A reset or step sends one frame to every process before reading any answer, so the processes run in
/// parallel, and each process handles all of its copies per frame, so the pipe round trip is paid once per
/// process rather than once per env.
///
/// Envs are numbered `0..n` across the pool; process `p` serves `p * envs_per_process ..`. When a call
/// fails (a Python exception names its env; a dead or hung process names its cause), the results of that
/// call are dropped and every env it addressed must be reset before it is stepped again.
pub struct PythonEnvPool {
    processes: Vec<BridgeProcess>,
    per_process: usize,
    n_envs: usize,
    tokens_per_env: usize,
    /// Per process, for the call being made: (position in the caller's list, local env index) ...
    routes: Vec<Vec<(usize, u32)>>,
    /// ... the local env indices alone, and their seeds or action tokens (reused buffers).
    local_envs: Vec<Vec<u32>>,
    seeds: Vec<Vec<u64>>,
    actions: Vec<Vec<u32>>,
}

impl PythonEnvPool {
    /// Starts every process at once, then reads their handshakes (startup costs overlap).
    pub fn spawn(opts: &BridgeOptions, n_envs: usize) -> Result<Self, EnvError> {
        if n_envs == 0 || opts.envs_per_process == 0 {
            return Err(EnvError::BadArgument(format!(
                "a Python env pool needs at least one env and one env per process (asked for {n_envs} envs, \
                 {} per process)",
                opts.envs_per_process
            )));
        }
        let per = opts.envs_per_process;
        let mut processes = (0..n_envs.div_ceil(per))
            .map(|p| BridgeProcess::start(opts, per.min(n_envs - p * per), Some(p * per)))
            .collect::<Result<Vec<_>, _>>()?;
        for p in &mut processes {
            p.finish_handshake()?;
        }
        let first = processes[0].spec.clone();
        if let Some(i) = processes.iter().position(|p| p.spec != first) {
            return Err(EnvError::Bridge(format!(
                "process {i} of the pool describes a different environment than process 0: {:?} vs {first:?}",
                processes[i].spec
            )));
        }
        let n_proc = processes.len();
        Ok(PythonEnvPool {
            tokens_per_env: first.n_agents * first.action_dims,
            processes,
            per_process: per,
            n_envs,
            routes: vec![Vec::new(); n_proc],
            local_envs: vec![Vec::new(); n_proc],
            seeds: vec![Vec::new(); n_proc],
            actions: vec![Vec::new(); n_proc],
        })
    }

    /// Envs in the pool.
    pub fn len(&self) -> usize {
        self.n_envs
    }

    pub fn is_empty(&self) -> bool {
        self.n_envs == 0
    }

    pub fn n_processes(&self) -> usize {
        self.processes.len()
    }

    pub fn envs_per_process(&self) -> usize {
        self.per_process
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.processes[0].spec
    }

    /// Process `p`'s handshake (its `n_envs` says how many copies it serves).
    pub fn hello(&self, process: usize) -> &Hello {
        self.processes[process]
            .hello
            .as_ref()
            .expect("handshake read")
    }

    /// Process ids, one per process.
    pub fn pids(&self) -> Vec<u32> {
        self.processes.iter().map(|p| p.pid).collect()
    }

    /// The process that serves env `env`.
    pub fn process_of(&self, env: usize) -> usize {
        env / self.per_process
    }

    /// Resets every env; `seeds[i]` for env `i`.
    pub fn reset_all(&mut self, seeds: &[u64]) -> Result<Vec<Observation>, EnvError> {
        self.check_len("seeds", seeds.len(), self.n_envs)?;
        let envs: Vec<usize> = (0..self.n_envs).collect();
        self.reset_envs(&envs, seeds)
    }

    /// Resets envs `envs` (distinct) with `seeds`; the observations come back in the order of `envs`.
    pub fn reset_envs(
        &mut self,
        envs: &[usize],
        seeds: &[u64],
    ) -> Result<Vec<Observation>, EnvError> {
        self.check_len("seeds", seeds.len(), envs.len())?;
        self.route(envs)?;
        let mut bufs = std::mem::take(&mut self.seeds);
        for (route, buf) in self.routes.iter().zip(&mut bufs) {
            buf.clear();
            buf.extend(route.iter().map(|&(at, _)| seeds[at]));
        }
        let r = self.exchange(
            |p, envs, i| p.send_reset(envs, &bufs[i]),
            BridgeProcess::recv_reset,
        );
        self.seeds = bufs;
        Ok(self.in_caller_order(r?, envs.len()))
    }

    /// Steps every env; `actions` holds env 0's tokens, then env 1's, ... (`n_agents * action_dims` each).
    /// Every env's actions are checked before anything is sent, so a refused call changes nothing.
    pub fn step_all(&mut self, actions: &[u32]) -> Result<Vec<Step>, EnvError> {
        let per = self.tokens_per_env;
        self.check_len("action tokens", actions.len(), per * self.n_envs)?;
        let envs: Vec<usize> = (0..self.n_envs).collect();
        self.route(&envs)?;
        let mut bufs = std::mem::take(&mut self.actions);
        let mut checked = Ok(());
        for (i, buf) in bufs.iter_mut().enumerate() {
            buf.clear();
            for &(at, _) in &self.routes[i] {
                buf.extend_from_slice(&actions[at * per..(at + 1) * per]);
            }
            if checked.is_ok() {
                checked = self.processes[i].check_step(&self.local_envs[i], buf);
            }
        }
        let r = checked.and_then(|()| {
            self.exchange(
                |p, envs, i| p.send_step(envs, &bufs[i]),
                BridgeProcess::recv_step,
            )
        });
        self.actions = bufs;
        Ok(self.in_caller_order(r?, self.n_envs))
    }

    fn check_len(&self, what: &str, got: usize, want: usize) -> Result<(), EnvError> {
        if got == want {
            return Ok(());
        }
        Err(EnvError::BadArgument(format!(
            "python env pool of {} envs: got {got} {what}, expected {want}",
            self.n_envs
        )))
    }

    /// Fills `routes` and `local_envs` for a call addressing `envs`.
    fn route(&mut self, envs: &[usize]) -> Result<(), EnvError> {
        self.routes.iter_mut().for_each(Vec::clear);
        self.local_envs.iter_mut().for_each(Vec::clear);
        let mut seen = vec![false; self.n_envs];
        for (at, &e) in envs.iter().enumerate() {
            if e >= self.n_envs || std::mem::replace(&mut seen[e], true) {
                return Err(EnvError::BadArgument(format!(
                    "python env pool: env index {e} is out of range 0..{} or named twice",
                    self.n_envs
                )));
            }
            let (p, local) = (e / self.per_process, (e % self.per_process) as u32);
            self.routes[p].push((at, local));
            self.local_envs[p].push(local);
        }
        Ok(())
    }

    /// Sends to every routed process (`send(process, local envs, process index)`), then reads every
    /// answer that is owed, also after an error, so that no stale answer is left in a pipe. On error
    /// every addressed env is left needing a reset.
    fn exchange<T>(
        &mut self,
        send: impl Fn(&mut BridgeProcess, &[u32], usize) -> Result<(), EnvError>,
        recv: fn(&mut BridgeProcess) -> Result<Vec<T>, EnvError>,
    ) -> Result<Vec<Vec<T>>, EnvError> {
        let mut first_err = None;
        let mut sent = vec![false; self.processes.len()];
        for (i, (p, envs)) in self.processes.iter_mut().zip(&self.local_envs).enumerate() {
            if envs.is_empty() {
                continue;
            }
            match send(p, envs, i) {
                Ok(()) => sent[i] = true,
                Err(e) => {
                    first_err = Some(e);
                    break;
                }
            }
        }
        let mut out = Vec::with_capacity(self.processes.len());
        for (p, &was_sent) in self.processes.iter_mut().zip(&sent) {
            match if was_sent { recv(p) } else { Ok(Vec::new()) } {
                Ok(v) => out.push(v),
                Err(e) => {
                    first_err.get_or_insert(e);
                    out.push(Vec::new());
                }
            }
        }
        match first_err {
            None => Ok(out),
            Some(e) => {
                for (p, envs) in self.processes.iter_mut().zip(&self.local_envs) {
                    for &e in envs {
                        p.running[e as usize] = false;
                    }
                }
                Err(e)
            }
        }
    }

    /// Puts per-process results back in the order of the caller's env list.
    fn in_caller_order<T>(&self, per_process: Vec<Vec<T>>, n: usize) -> Vec<T> {
        let mut slots: Vec<Option<T>> = (0..n).map(|_| None).collect();
        for (route, results) in self.routes.iter().zip(per_process) {
            for (&(at, _), r) in route.iter().zip(results) {
                slots[at] = Some(r);
            }
        }
        slots
            .into_iter()
            .map(|s| s.expect("every routed env answered"))
            .collect()
    }
}
