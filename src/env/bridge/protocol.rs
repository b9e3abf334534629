//! Wire format shared with `python/marie_bridge/protocol.py` (see `docs/bridge.md`).
//!
//! Frame: `b"MB"`, `u8` protocol version, `u8` type, `u32` payload length (little-endian), payload.
//! One process serves `n_envs` copies of an environment: RESET and STEP name the copies they address
//! (`u32 count | u32 env[count] | body per env`), and the reply holds one block per named copy, in order.
//! Version 3: the process may be asked (`--no-state`) to leave the global state out of observation blocks;
//! HELLO's `sends_state` says whether blocks carry it.
//! Version 4: an env whose every action is always available (binned continuous actions) says
//! `sends_avail: false` and blocks leave the avail mask out; this side fills all ones.
//! Nothing read from the pipe is trusted: the magic, version, type and length are checked before any
//! allocation, and every payload must have exactly the size the handshake implies.

use std::io::{self, Read};

use serde::Deserialize;

use crate::env::{ActionSpace, Observation, Step, StepInfo};

pub const MAGIC: [u8; 2] = *b"MB";
pub const VERSION: u8 = 4;
pub const HEADER_LEN: usize = 8;
/// reward f32, flags u8, 3 pad bytes, dead_allies u32, dead_enemies u32
pub const STEP_HEAD_LEN: usize = 16;
/// Largest request the Python side accepts (`MAX_INCOMING` in `protocol.py`).
pub const MAX_REQUEST_BYTES: usize = 16 << 20;

pub const RESET: u8 = 0x01;
pub const STEP: u8 = 0x02;
pub const CLOSE: u8 = 0x03;
pub const HELLO: u8 = 0x10;
pub const OBSERVATIONS: u8 = 0x11;
pub const STEP_RESULTS: u8 = 0x12;
pub const ERROR: u8 = 0x1F;

const FLAG_TERMINATED: u8 = 1;
const FLAG_TRUNCATED: u8 = 2;
const FLAG_WON: u8 = 4;

/// Why reading a frame failed.
#[derive(Debug)]
pub enum ReadError {
    /// The stream ended (cleanly, before a header, or in the middle of a frame).
    Eof,
    Io(io::Error),
    /// The bytes are not a frame we accept.
    Malformed(String),
}

/// Appends one frame to `out`.
pub fn encode_frame(kind: u8, payload: &[u8], out: &mut Vec<u8>) {
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(kind);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(payload);
}

/// Bytes of a RESET or STEP frame for `count` envs with `body` bytes each.
pub fn request_len(count: usize, body: usize) -> usize {
    HEADER_LEN + 4 + count * (4 + body)
}

/// Appends a RESET or STEP frame: `u32 count | u32 env[count] | body` (`body` holds every env's part).
pub fn encode_request(kind: u8, envs: &[u32], body: &[u8], out: &mut Vec<u8>) {
    let len = 4 + 4 * envs.len() + body.len();
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(kind);
    out.extend_from_slice(&(len as u32).to_le_bytes());
    out.extend_from_slice(&(envs.len() as u32).to_le_bytes());
    out.extend_from_slice(bytemuck::cast_slice(envs));
    out.extend_from_slice(body);
}

/// Splits a reply (`u32 count | count blocks of block_len bytes`) into its blocks; `count` must be `expect`.
pub fn reply_blocks(p: &[u8], expect: usize, block_len: usize) -> Result<Vec<&[u8]>, String> {
    if p.len() < 4 {
        return Err(format!("reply of {} bytes has no env count", p.len()));
    }
    let count = u32::from_le_bytes([p[0], p[1], p[2], p[3]]) as usize;
    if count != expect {
        return Err(format!(
            "reply for {count} envs, the request named {expect}"
        ));
    }
    let want = 4 + expect * block_len;
    if p.len() != want {
        return Err(format!(
            "reply of {} bytes, the handshake implies {want} for {expect} envs",
            p.len()
        ));
    }
    Ok(p[4..].chunks_exact(block_len).collect())
}

/// Checks a header; returns (type, payload length).
pub fn parse_header(h: &[u8; HEADER_LEN], max_payload: usize) -> Result<(u8, usize), String> {
    if h[0..2] != MAGIC {
        return Err(format!(
            "bad magic {:02x?} (expected \"MB\"); the stream starts with {:?}",
            &h[0..2],
            String::from_utf8_lossy(h)
        ));
    }
    if h[2] != VERSION {
        return Err(format!(
            "protocol version {} in frame, this side speaks {VERSION}",
            h[2]
        ));
    }
    let kind = h[3];
    if !matches!(kind, HELLO | OBSERVATIONS | STEP_RESULTS | ERROR) {
        return Err(format!("unknown frame type 0x{kind:02x}"));
    }
    let len = u32::from_le_bytes([h[4], h[5], h[6], h[7]]) as usize;
    if len > max_payload {
        return Err(format!(
            "frame of {len} bytes exceeds the limit of {max_payload} bytes; refused"
        ));
    }
    Ok((kind, len))
}

fn read_full<R: Read>(r: &mut R, buf: &mut [u8]) -> Result<(), ReadError> {
    r.read_exact(buf).map_err(|e| {
        if e.kind() == io::ErrorKind::UnexpectedEof {
            ReadError::Eof
        } else {
            ReadError::Io(e)
        }
    })
}

/// Reads one frame into `buf` (resized to the payload); returns its type.
pub fn read_frame<R: Read>(
    r: &mut R,
    max_payload: usize,
    buf: &mut Vec<u8>,
) -> Result<u8, ReadError> {
    let mut h = [0u8; HEADER_LEN];
    read_full(r, &mut h)?;
    let (kind, len) = parse_header(&h, max_payload).map_err(ReadError::Malformed)?;
    buf.resize(len, 0);
    read_full(r, buf)?;
    Ok(kind)
}

/// The handshake the Python side sends first.
#[derive(Clone, Debug, Deserialize, serde::Serialize, PartialEq)]
pub struct Hello {
    pub protocol: u32,
    pub adapter: String,
    pub name: String,
    /// Copies of the environment the process serves.
    pub n_envs: usize,
    pub n_agents: usize,
    pub obs_dim: usize,
    /// The environment's global state size (sent only if `sends_state`).
    pub state_dim: usize,
    /// Observation blocks carry the state (false when the process was started with `--no-state`).
    pub sends_state: bool,
    /// Observation blocks carry the avail mask (false: every action is always available, all ones).
    pub sends_avail: bool,
    pub n_actions: usize,
    pub action_dims: usize,
    pub episode_limit: usize,
    pub action_space: WireActionSpace,
    pub agents: Vec<String>,
    /// Each agent's own observation size before zero padding to `obs_dim`.
    pub obs_dims: Vec<usize>,
    /// Each agent's own action token count before padding to `action_dims`.
    pub agent_action_dims: Vec<usize>,
    #[serde(default)]
    pub python: String,
    #[serde(default)]
    pub numpy: String,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum WireActionSpace {
    Discrete,
    BinnedContinuous { low: Vec<f32>, high: Vec<f32> },
}

impl From<WireActionSpace> for ActionSpace {
    fn from(w: WireActionSpace) -> Self {
        match w {
            WireActionSpace::Discrete => ActionSpace::Discrete,
            WireActionSpace::BinnedContinuous { low, high } => {
                ActionSpace::BinnedContinuous { low, high }
            }
        }
    }
}

/// An ERROR frame.
#[derive(Clone, Debug, Deserialize)]
pub struct ErrorMsg {
    pub kind: String,
    pub message: String,
    #[serde(default)]
    pub traceback: String,
    /// The env copy (index within the process) that raised, if the error belongs to one.
    #[serde(default)]
    pub env: Option<usize>,
    #[serde(default)]
    pub module: Option<String>,
    #[serde(default)]
    pub pip_command: Option<String>,
}

/// Payload sizes fixed by the handshake.
#[derive(Clone, Copy, Debug)]
pub struct Sizes {
    pub obs: usize,
    /// State floats per block (0 when the state is not sent).
    pub state: usize,
    /// Avail mask entries per observation (`n_agents * n_actions`).
    pub avail: usize,
    /// Blocks carry the mask (else it is all ones and not on the wire).
    pub sends_avail: bool,
}

impl Sizes {
    pub fn observation_bytes(&self) -> usize {
        4 * self.obs + 4 * self.state + self.avail_bytes()
    }

    /// Mask bytes per block on the wire.
    pub fn avail_bytes(&self) -> usize {
        if self.sends_avail {
            self.avail
        } else {
            0
        }
    }
}

fn f32s(bytes: &[u8], out: &mut Vec<f32>) {
    out.clear();
    out.extend(
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
}

/// Decodes an OBSERVATION block of exactly `sizes.observation_bytes()` bytes into `out`.
pub fn decode_observation(p: &[u8], sizes: Sizes, out: &mut Observation) -> Result<(), String> {
    if p.len() != sizes.observation_bytes() {
        return Err(format!(
            "observation block of {} bytes, the handshake implies {}",
            p.len(),
            sizes.observation_bytes()
        ));
    }
    let (o, rest) = p.split_at(4 * sizes.obs);
    let (s, a) = rest.split_at(4 * sizes.state);
    if let Some(bad) = a.iter().find(|&&b| b > 1) {
        return Err(format!("avail mask byte {bad} is neither 0 nor 1"));
    }
    f32s(o, &mut out.obs);
    f32s(s, &mut out.state);
    out.avail_actions.clear();
    if sizes.sends_avail {
        out.avail_actions.extend(a.iter().map(|&b| b as f32));
    } else {
        out.avail_actions.resize(sizes.avail, 1.0);
    }
    Ok(())
}

/// Decodes one env's STEP_RESULTS block (head and observation block).
pub fn decode_step(p: &[u8], sizes: Sizes) -> Result<Step, String> {
    if p.len() != STEP_HEAD_LEN + sizes.observation_bytes() {
        return Err(format!(
            "step result of {} bytes, the handshake implies {}",
            p.len(),
            STEP_HEAD_LEN + sizes.observation_bytes()
        ));
    }
    let reward = f32::from_le_bytes([p[0], p[1], p[2], p[3]]);
    let flags = p[4];
    if flags & !(FLAG_TERMINATED | FLAG_TRUNCATED | FLAG_WON) != 0 || p[5..8] != [0, 0, 0] {
        return Err(format!(
            "step result flags {flags:#04x} / padding {:02x?} invalid",
            &p[5..8]
        ));
    }
    let dead_allies = u32::from_le_bytes([p[8], p[9], p[10], p[11]]) as usize;
    let dead_enemies = u32::from_le_bytes([p[12], p[13], p[14], p[15]]) as usize;
    let mut observation = Observation::default();
    decode_observation(&p[STEP_HEAD_LEN..], sizes, &mut observation)?;
    Ok(Step {
        observation,
        reward,
        terminated: flags & FLAG_TERMINATED != 0,
        truncated: flags & FLAG_TRUNCATED != 0,
        info: StepInfo {
            won: flags & FLAG_WON != 0,
            dead_allies,
            dead_enemies,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_checks() {
        let mut f = Vec::new();
        encode_frame(HELLO, b"{}", &mut f);
        let h: [u8; 8] = f[..8].try_into().unwrap();
        assert_eq!(parse_header(&h, 100), Ok((HELLO, 2)));
        assert!(parse_header(&h, 1).unwrap_err().contains("exceeds"));
        let mut bad = h;
        bad[0] = b'X';
        assert!(parse_header(&bad, 100).unwrap_err().contains("magic"));
        let mut bad = h;
        bad[2] = 9;
        assert!(parse_header(&bad, 100).unwrap_err().contains("version"));
        let mut bad = h;
        bad[3] = RESET; // a request type is never a reply
        assert!(parse_header(&bad, 100).unwrap_err().contains("type"));
    }

    #[test]
    fn truncated_frame_is_eof() {
        let mut f = Vec::new();
        encode_frame(OBSERVATIONS, &[1, 2, 3, 4], &mut f);
        f.truncate(10);
        let mut buf = Vec::new();
        assert!(matches!(
            read_frame(&mut &f[..], 100, &mut buf),
            Err(ReadError::Eof)
        ));
    }

    #[test]
    fn requests_and_replies_carry_env_lists() {
        let mut f = Vec::new();
        encode_request(
            STEP,
            &[0, 2],
            bytemuck::cast_slice(&[7u32, 8, 9, 10]),
            &mut f,
        );
        assert_eq!(f.len(), request_len(2, 8));
        let h: [u8; 8] = f[..8].try_into().unwrap();
        assert_eq!(
            u32::from_le_bytes(h[4..8].try_into().unwrap()) as usize,
            f.len() - 8
        );
        let words: Vec<u32> = f[8..]
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(words, vec![2, 0, 2, 7, 8, 9, 10]);

        let mut reply = 3u32.to_le_bytes().to_vec();
        reply.extend_from_slice(&[1, 2, 3, 4, 5, 6]);
        let blocks = reply_blocks(&reply, 3, 2).unwrap();
        assert_eq!(blocks, vec![&[1u8, 2][..], &[3, 4], &[5, 6]]);
        assert!(reply_blocks(&reply, 2, 2)
            .unwrap_err()
            .contains("request named 2"));
        assert!(reply_blocks(&reply[..9], 3, 2)
            .unwrap_err()
            .contains("9 bytes"));
        assert!(reply_blocks(&reply[..3], 3, 2)
            .unwrap_err()
            .contains("no env count"));
    }

    #[test]
    fn step_sizes_are_exact() {
        let sizes = Sizes {
            obs: 2,
            state: 1,
            avail: 2,
            sends_avail: true,
        };
        let mut p = vec![0u8; STEP_HEAD_LEN + sizes.observation_bytes()];
        p[0..4].copy_from_slice(&1.5f32.to_le_bytes());
        p[4] = 1 | 4;
        let n = p.len();
        p[n - 1] = 1;
        let s = decode_step(&p, sizes).unwrap();
        assert_eq!(s.reward, 1.5);
        assert!(s.terminated && s.info.won && !s.truncated);
        assert_eq!(s.observation.avail_actions, vec![0.0, 1.0]);
        assert!(decode_step(&p[..n - 1], sizes).is_err());
        p[n - 1] = 7;
        assert!(decode_step(&p, sizes).unwrap_err().contains("avail"));
    }

    #[test]
    fn masks_not_sent_are_all_ones() {
        let sizes = Sizes {
            obs: 2,
            state: 0,
            avail: 3,
            sends_avail: false,
        };
        assert_eq!(sizes.observation_bytes(), 8);
        let mut p = vec![0u8; STEP_HEAD_LEN + 8];
        p[STEP_HEAD_LEN..STEP_HEAD_LEN + 4].copy_from_slice(&2.5f32.to_le_bytes());
        let s = decode_step(&p, sizes).unwrap();
        assert_eq!(s.observation.obs, vec![2.5, 0.0]);
        assert_eq!(s.observation.avail_actions, vec![1.0; 3]);
        // a block that carries a mask anyway has the wrong size
        p.extend_from_slice(&[1, 1, 1]);
        assert!(decode_step(&p, sizes)
            .unwrap_err()
            .contains("handshake implies"));
    }
}
