//! The MARIE loop (Algorithm 1 of the paper) and the model-free MAPPO baseline, with evaluation,
//! logging, checkpoints and exact resume.
//!
//! Collect full episodes with the current actor acting on tokenizer reconstructions; every
//! `train_every` new steps (once the buffer holds `min_buffer`): tokenizer steps, world-model steps
//! (after `wm_warmup_iters`), then imagination + PPO rounds (after `actor_warmup_iters`).
//! Checkpoints are taken between episodes, so a resumed run replays exactly what the uninterrupted one does.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::agent::act::HeadValues;
use crate::agent::ppo::{episode_lambda_returns, PpoConfig, PpoSource, PpoStep, ValueNorm};
use crate::agent::{Actor, AgentDims, Critic, PolicyKind};
use crate::env::registry::{make_env_with, EnvOptions};
use crate::env::{ActionSpace, EnvSpec, MultiAgentEnv};

use crate::graph::checkpoint;
use crate::graph::ops::optim::AdamWConfig;
use crate::graph::params::ParamStore;
use crate::graph::{Device, Executor, Graph, Meta, Tensor};
use crate::rng::Rng;
use crate::train::config::TrainConfig;
use crate::train::logger::{names, EvalRecord, Logger, Progress, RunInfo};
use crate::train::replay::{ReplayBuffer, ReplaySpec, Sampling, Transition};
use crate::world_model::dynamics::token_segments;
use crate::world_model::imagine::{Imagination, ImagineShape};
use crate::world_model::train::{
    TokenizerStep, WindowShape, WorldModelStep, TOKENIZER_STATS, WORLD_MODEL_STATS,
};
use crate::world_model::{Aggregation, Dynamics, ObsTokenizer, RewardLoss, WorldModelDims};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Graph(#[from] crate::graph::GraphError),
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
    #[error(transparent)]
    Config(#[from] crate::train::config::ConfigError),
    #[error("io error: {0}")]
    Io(#[from] std::io::Error),
    #[error("{what} became {value} at env step {step}; stopping (the last good checkpoint is kept in {dir})")]
    NonFinite {
        what: String,
        value: f32,
        step: u64,
        dir: String,
    },
    #[error("cannot resume from {dir}: {msg}")]
    Resume { dir: String, msg: String },
    #[error("config: {0}")]
    Unsupported(String),
}

pub type Result<T> = std::result::Result<T, TrainError>;

/// The world-model and agent sizes a config asks for on an environment.
pub fn dims_from_config(cfg: &TrainConfig, spec: &EnvSpec) -> Result<(WorldModelDims, AgentDims)> {
    match (&spec.action_space, cfg.actor.policy.as_str()) {
        (ActionSpace::Discrete, "categorical") => {
            let default_bins = crate::train::config::EnvConfig::default().action_bins;
            if cfg.env.action_bins != default_bins {
                return Err(TrainError::Unsupported(format!(
                    "env.action_bins = {} bins continuous actions, but {} has discrete actions: remove \
                     env.action_bins",
                    cfg.env.action_bins, spec.name
                )));
            }
        }
        (ActionSpace::BinnedContinuous { .. }, "binned" | "gaussian") => {
            if spec.n_actions != cfg.env.action_bins {
                return Err(TrainError::Unsupported(format!(
                    "env.action_bins = {} but {} bins each continuous action into {} levels; set \
                     env.action_bins = {}",
                    cfg.env.action_bins, spec.name, spec.n_actions, spec.n_actions
                )));
            }
        }
        (ActionSpace::Discrete, p) => {
            return Err(TrainError::Unsupported(format!(
                "actor.policy = '{p}' is for continuous actions, but {} has discrete actions; use \
                 actor.policy = \"categorical\"",
                spec.name
            )))
        }
        (ActionSpace::BinnedContinuous { .. }, p) => {
            return Err(TrainError::Unsupported(format!(
                "actor.policy = '{p}' does not fit {}: its {} continuous action dimensions per agent are \
                 binned into {} levels; use actor.policy = \"gaussian\" or \"binned\"",
                spec.name, spec.action_dims, spec.n_actions
            )))
        }
    }
    let t = &cfg.tokenizer;
    let w = &cfg.world_model;
    let p = &cfg.perceiver;
    let aggregation = match w.aggregation.as_str() {
        "perceiver" => Aggregation::Perceiver,
        "self_attention" => Aggregation::SelfAttention,
        "none" => Aggregation::None,
        o => {
            return Err(TrainError::Unsupported(format!(
                "world_model.aggregation = '{o}' (perceiver | self_attention | none)"
            )))
        }
    };
    let reward_loss = match w.reward_loss.as_str() {
        "smooth_l1" => RewardLoss::SmoothL1,
        "hl_gauss" => RewardLoss::HlGauss {
            bins: w.hl_gauss_bins,
            low: -(w.hl_gauss_range as f32),
            high: w.hl_gauss_range as f32,
            sigma_bins: w.hl_gauss_sigma as f32,
        },
        o => {
            return Err(TrainError::Unsupported(format!(
                "world_model.reward_loss = '{o}' (smooth_l1 | hl_gauss)"
            )))
        }
    };
    if w.centralized && aggregation != Aggregation::None {
        return Err(TrainError::Unsupported(format!(
            "world_model.centralized = true models the joint sequence without aggregation; set world_model.aggregation = \"none\" (it is '{}')",
            w.aggregation
        )));
    }
    let (tokens, codes, tokenization) = match w.tokenization.as_str() {
        "vq" => (
            t.tokens_per_obs,
            t.codebook_size,
            crate::world_model::Tokenization::Vq,
        ),
        // One token per observation dimension; SMAC observations lie in [-1, 1].
        "bins" => (
            spec.obs_dim,
            t.codebook_size,
            crate::world_model::Tokenization::Bins {
                low: -1.0,
                high: 1.0,
            },
        ),
        o => {
            return Err(TrainError::Unsupported(format!(
                "world_model.tokenization = '{o}' (vq | bins)"
            )))
        }
    };
    let wm = WorldModelDims {
        n_agents: spec.n_agents,
        obs_dim: spec.obs_dim,
        n_actions: spec.n_actions,
        action_dims: spec.action_dims,
        tokens,
        codes,
        code_dim: t.code_dim,
        tokenizer_hidden: t.hidden,
        tokenizer_layers: t.layers,
        width: w.width,
        layers: w.layers,
        heads: w.heads,
        mlp_mult: w.mlp_mult,
        dropout: w.dropout as f32,
        // Imagination of horizon H runs K + (H-1)(K + D + 1) positions, within the table's
        // context_steps * (K + D + 1) rows (the config requires imagination.horizon <= context_steps).
        context_steps: w.context_steps,
        perceiver_cross_heads: p.cross_heads,
        perceiver_heads: p.heads,
        perceiver_dropout: p.dropout as f32,
        perceiver_head_dim: p.head_dim,
        perceiver_self_blocks: p.self_attn_blocks,
        perceiver_ff_hidden: p.ff_mult * w.width,
        aggregation,
        reward_loss,
        tokenization,
        head_hidden: w.width,
        predict_avail: w.predict_avail,
        centralized: w.centralized,
    };
    let ad = AgentDims {
        n_agents: spec.n_agents,
        obs_dim: spec.obs_dim,
        n_actions: spec.n_actions,
        action_dims: spec.action_dims,
        frame_stack: cfg.actor.frame_stack.max(1),
        policy: match cfg.actor.policy.as_str() {
            "gaussian" => PolicyKind::Gaussian {
                std_scale: cfg.actor.std_scale as f32,
            },
            _ => PolicyKind::Categorical,
        },
        actor_hidden: cfg.actor.hidden.clone(),
        actor_layer_norm: cfg.actor.layer_norm,
        critic_width: cfg.critic.hidden,
        critic_heads: cfg.critic.attn_heads,
        critic_layers: cfg.critic.attn_layers,
        critic_ff: cfg.critic.attn_ff,
    };
    Ok((wm, ad))
}

fn ppo_config(cfg: &TrainConfig) -> PpoConfig {
    let p = &cfg.ppo;
    PpoConfig {
        gamma: p.gamma as f32,
        lambda: p.lambda as f32,
        clip: p.clip as f32,
        entropy_coef: p.entropy_coef as f32,
        value_coef: p.value_coef as f32,
        epochs: p.epochs,
        minibatches: p.minibatches,
        lr: p.lr as f32,
        weight_decay: p.weight_decay as f32,
        max_grad_norm: p.grad_clip as f32,
        huber_delta: (cfg.critic.huber_delta > 0.0).then_some(cfg.critic.huber_delta as f32),
        value_norm: cfg.critic.value_norm,
    }
}

/// The actor acting on (reconstructed) observations: `obs [N, od]`, `prev [N, (F-1)*od]` (earlier
/// reconstructions, oldest first), `avail [N, A]` -> the head's outputs (masked logits `[N, D, A]`, or
/// Gaussian means `[N, D]` and stds `[D]`: `ActionDist::head`) and the reconstruction.
struct PolicyGraph {
    exe: Executor,
    head: Vec<Tensor>,
    recon: Tensor,
}

impl PolicyGraph {
    fn build(
        device: &Device,
        store: &ParamStore,
        tok: Option<&ObsTokenizer>,
        actor: &Actor,
        ad: &AgentDims,
        clamp: bool,
    ) -> Result<PolicyGraph> {
        let (n, od, f) = (ad.n_agents, ad.obs_dim, ad.frame_stack);
        let mut g = Graph::new();
        let obs = g.input_f32("obs", &[n, od])?;
        let avail = g.input_f32("avail", &[n, ad.n_actions])?;
        let recon = match tok {
            Some(t) => {
                let toks = t.tokenize(&mut g, store, obs)?;
                t.decode_tokens(&mut g, store, toks, clamp)?
            }
            None => g.affine(obs, 1.0, 0.0)?,
        };
        let stack = if f > 1 {
            let prev = g.input_f32("prev", &[n, (f - 1) * od])?;
            g.concat(&[prev, recon], 1)?
        } else {
            recon
        };
        let head = actor.dist(&mut g, store, stack, avail)?.head();
        let mut outs = head.clone();
        outs.push(recon);
        let exe = Executor::compile(device, &g, store, &outs)?;
        Ok(PolicyGraph { exe, head, recon })
    }
}

/// Everything a run owns. `state()` and `restore()` cover what a checkpoint must hold beyond the store.
pub struct Trainer {
    pub cfg: TrainConfig,
    pub device: Device,
    pub store: ParamStore,
    pub spec: EnvSpec,
    env: Box<dyn MultiAgentEnv>,
    eval_env: Box<dyn MultiAgentEnv>,
    ad: AgentDims,
    reward_loss: RewardLoss,
    /// Tokens per world-model sequence and step.
    step_tokens: usize,
    /// World-model sequences per environment step (agents, or 1 when centralized).
    wm_sequences: usize,
    tok: Option<ObsTokenizer>,
    policy: PolicyGraph,
    tok_step: Option<TokenizerStep>,
    wm_step: Option<WorldModelStep>,
    imag: Option<(Imagination, Executor)>,
    ppo: PpoStep,
    ppo_cfg: PpoConfig,
    mappo: Option<MappoReturns>,
    /// MAPPO: one record per real step since the last training iteration (at most `train_every`),
    /// aligned with the replay buffer's newest steps.
    mappo_pending: Vec<PendingStep>,
    pub replay: ReplayBuffer,
    rng: Rng,
    act_rng: Rng,
    pub counters: Counters,
    /// None when a checkpoint is only loaded to act (eval, render): the run directory stays untouched.
    logger: Option<Logger>,
    progress: Progress,
    pub out: PathBuf,
}

/// Loop counters (saved in checkpoints).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Counters {
    pub env_steps: u64,
    pub episodes: u64,
    pub iterations: u64,
    pub steps_since_train: u64,
    pub next_eval: u64,
    pub next_checkpoint: u64,
    pub eval_rounds: u64,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct SavedState {
    counters: Counters,
    rng: u64,
    act_rng: u64,
    adapter: String,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    Fresh,
    Resume,
    Load,
}

/// How the trainer (and `info`) builds its environments from the config.
pub fn env_options(cfg: &TrainConfig) -> Result<EnvOptions> {
    let mut opts = EnvOptions {
        reward_sparse: cfg.env.reward_sparse,
        // Nothing here reads the global state (the critic sees decoded observations), so a Python
        // env need not compute or send it.
        global_state: false,
        obs_agent_id: cfg.env.obs_agent_id,
        obs_last_action: cfg.env.obs_last_action,
        ..EnvOptions::default()
    };
    // Bridge adapters bin continuous actions themselves (`bins`); `dims_from_config` checks the result.
    if cfg.env.action_bins != crate::train::config::EnvConfig::default().action_bins {
        if !cfg.env.name.starts_with("python:") {
            return Err(TrainError::Unsupported(format!(
                "env.action_bins = {} applies to binned continuous actions, which only Python \
                 bridge environments have; {} has discrete actions: remove env.action_bins",
                cfg.env.action_bins, cfg.env.name
            )));
        }
        opts.env_args.push(format!("bins={}", cfg.env.action_bins));
    }
    Ok(opts)
}

/// A trained policy as an environment `Policy` (for `marie-gpu render --checkpoint`).
pub struct CheckpointPolicy {
    pub trainer: Trainer,
    pub greedy: bool,
    prev: Vec<f32>,
}

impl CheckpointPolicy {
    pub fn new(trainer: Trainer, greedy: bool) -> CheckpointPolicy {
        let prev = trainer.fresh_history();
        CheckpointPolicy {
            trainer,
            greedy,
            prev,
        }
    }
}

impl crate::env::policy::Policy for CheckpointPolicy {
    fn act(
        &mut self,
        obs: &crate::env::Observation,
        _: &EnvSpec,
    ) -> std::result::Result<Vec<u32>, crate::env::EnvError> {
        let mut prev = std::mem::take(&mut self.prev);
        let acts = self
            .trainer
            .act(&obs.obs, &obs.avail_actions, &mut prev, self.greedy)
            .map_err(|e| crate::env::EnvError::Policy(e.to_string()))?;
        self.prev = prev;
        Ok(acts)
    }
    fn reset(&mut self) {
        self.prev = self.trainer.fresh_history();
    }
}

/// Time spent per phase, for `charts/time_*` and the benchmark split.
#[derive(Clone, Debug, Default)]
pub struct PhaseTimes {
    pub collect: f64,
    pub tokenizer: f64,
    pub world_model: f64,
    pub imagination: f64,
    pub ppo: f64,
}

impl Trainer {
    /// Builds every model and graph. `resume` restores a checkpoint from `out` when it has one.
    pub fn new(device: Device, cfg: TrainConfig, out: &Path, resume: bool) -> Result<Trainer> {
        Self::build(
            device,
            cfg,
            out,
            if resume { Mode::Resume } else { Mode::Fresh },
        )
    }

    /// Loads the last checkpoint of a run directory to act with its policy (no logging, no training).
    pub fn load(device: Device, dir: &Path) -> Result<Trainer> {
        let text = std::fs::read_to_string(dir.join("config.toml"))?;
        let cfg = TrainConfig::from_toml_str(&text, &[])?;
        Self::build(device, cfg, dir, Mode::Load)
    }

    fn build(device: Device, cfg: TrainConfig, out: &Path, mode: Mode) -> Result<Trainer> {
        let resume = mode != Mode::Fresh;
        cfg.validate()?;
        let opts = env_options(&cfg)?;
        let env = make_env_with(&cfg.env.name, &opts)?;
        let eval_env = make_env_with(&cfg.env.name, &opts)?;
        let spec = env.spec().clone();
        let (wmd, ad) = dims_from_config(&cfg, &spec)?;
        let marie = match cfg.algo.as_str() {
            "marie" => true,
            "mappo" => false,
            o => {
                return Err(TrainError::Unsupported(format!(
                    "algo = '{o}' (marie | mappo)"
                )))
            }
        };
        let mut rng = Rng::new(23 + 100 * cfg.env.seed);
        let mut init_rng = rng.fork(1);
        let mut store = ParamStore::new();
        let (tok, dynm) = if marie {
            (
                Some(ObsTokenizer::new(&mut store, &mut init_rng, &wmd)?),
                Some(Dynamics::new(&mut store, &mut init_rng, &wmd)?),
            )
        } else {
            (None, None)
        };
        let actor = Actor::new(&mut store, &mut init_rng, &ad)?;
        let critic = Critic::new(&mut store, &mut init_rng, &ad)?;
        store.attach(&device)?;
        let clamp = cfg.tokenizer.clamp_recon;
        let policy = PolicyGraph::build(&device, &store, tok.as_ref(), &actor, &ad, clamp)?;
        let ppo_cfg = ppo_config(&cfg);
        let n = spec.n_agents;
        let (tok_step, wm_step, imag, ppo, mappo) = if let (Some(t), Some(d)) = (&tok, &dynm) {
            let tc = &cfg.tokenizer;
            let topt = clipped_adamw(tc.lr, tc.weight_decay, tc.grad_clip);
            // The bins ablation has no tokenizer to train.
            let ts = match t.vq() {
                Some(vq) => Some(TokenizerStep::build(
                    &device,
                    &mut store,
                    vq,
                    tc.batch * n,
                    &crate::world_model::train::TokenizerTraining {
                        commitment_beta: tc.commitment_beta as f32,
                        ema_decay: tc.ema_decay as f32,
                        ema_eps: tc.ema_eps as f32,
                    },
                    &topt,
                )?),
                None => None,
            };
            let wc = &cfg.world_model;
            let wopt = clipped_adamw(wc.lr, wc.weight_decay, wc.grad_clip);
            let shape = WindowShape {
                batch: wc.batch,
                agents: n,
                steps: wc.context_steps,
            };
            let ws = WorldModelStep::build(&device, &mut store, t, d, shape, &wopt)?;
            let ic = &cfg.imagination;
            let ishape = ImagineShape {
                streams: ic.n_rollouts,
                horizon: ic.horizon,
                obs_temperature: ic.obs_temperature as f32,
                clamp_obs: clamp,
                max_chunk_streams: 0,
            };
            let im = Imagination::build(&device, &mut store, t, d, &actor, &critic, &ad, ishape)?;
            if im.chunks > 1 {
                eprintln!(
                    "imagination: {} rollouts in {} chunks (one chunk's KV cache must fit the adapter's {} MiB storage binding)",
                    ic.n_rollouts,
                    im.chunks,
                    device.max_binding_bytes() >> 20
                );
            }
            let (ret_exe, ret_ids) =
                returns_graph(&device, &mut store, &im, &ppo_cfg, cfg.ppo.adv_eps as f32)?;
            let a = &im.arrays;
            let src = PpoSource::State {
                obs: a.obs,
                avail: a.avail,
                actions: a.actions,
                old_logp: a.logp,
                advantages: ret_ids.0,
                returns: ret_ids.1,
            };
            let ppo = PpoStep::build(
                &device,
                &mut store,
                &actor,
                &critic,
                &ad,
                im.shape.transitions() * ic.n_rollouts,
                &ppo_cfg,
                &src,
            )?;
            (ts, Some(ws), Some((im, ret_exe)), ppo, None)
        } else {
            let samples = cfg.train_loop.train_every as usize;
            let ppo = PpoStep::build(
                &device,
                &mut store,
                &actor,
                &critic,
                &ad,
                samples,
                &ppo_cfg,
                &PpoSource::Inputs,
            )?;
            let adv_eps = cfg.ppo.adv_eps as f32;
            let m = MappoReturns::build(
                &device, &mut store, &critic, &ad, samples, &ppo_cfg, adv_eps,
            )?;
            (None, None, None, ppo, Some(m))
        };
        let act_rng = rng.fork(2);
        // The GPU's random streams (imagination's Gumbel/Box-Muller draws, the world model's dropout masks)
        // are counters the kernels hash; they start from the run's seed so that seeds differ there too (a
        // resumed run restores them from the checkpoint).
        let mut gpu_seeds = rng.fork(3);
        // (created by `Imagination::build` and the world model's training step)
        for name in ["imag.seed", "wm.dropout_seed"] {
            if let Some(id) = store.id(name) {
                store.set_words(id, &[gpu_seeds.next_u32()])?;
            }
        }
        if device.is_cpu() {
            let slow = crate::graph::exec_cpu::fallback_ops_compiled();
            if !slow.is_empty() {
                eprintln!(
                    "warning: {} op(s) have no native CPU kernel and run through the f64 reference (slow): {}",
                    slow.len(),
                    slow.join(", ")
                );
            }
        }
        let replay = ReplayBuffer::new(ReplaySpec::from_env(&spec), cfg.replay.capacity);
        let run = RunInfo::from_config(&cfg);
        if mode != Mode::Load {
            std::fs::create_dir_all(out)?;
        }
        let counters = Counters {
            next_eval: 0,
            next_checkpoint: cfg.budget.checkpoint_every,
            ..Counters::default()
        };
        let mut t = Trainer {
            logger: match mode {
                Mode::Load => None,
                Mode::Resume => {
                    // The real resume point is read in `restore`; the logs are cut back to it.
                    let step = saved_step(out).map_err(|msg| TrainError::Resume {
                        dir: out.display().to_string(),
                        msg,
                    })?;
                    Some(Logger::resume(out, run.clone(), step, true)?)
                }
                Mode::Fresh => Some(Logger::create(out, run.clone(), true)?),
            },
            cfg,
            device,
            store,
            spec,
            env,
            eval_env,
            ad,
            reward_loss: wmd.reward_loss,
            step_tokens: wmd.step_tokens(),
            wm_sequences: wmd.sequences(),
            tok,
            policy,
            tok_step,
            wm_step,
            imag,
            ppo,
            ppo_cfg,
            mappo,
            mappo_pending: vec![],
            replay,
            rng,
            act_rng,
            counters: counters.clone(),
            progress: Progress::new(1.0, 0),
            out: out.to_path_buf(),
        };
        t.progress = Progress::new(
            t.cfg.budget.progress_every_secs,
            t.cfg.budget.total_env_steps,
        );
        if resume {
            t.restore()?;
        }
        if mode != Mode::Load {
            std::fs::write(out.join("config.toml"), t.cfg.to_toml())?;
        }
        Ok(t)
    }

    fn ckpt_dir(&self) -> PathBuf {
        self.out.join("checkpoint")
    }

    /// Writes weights, optimizer state and every GPU counter (safetensors), the replay buffer, RNG states and
    /// counters. Each file is written atomically; `checkpoint/state.json` is written last and names the step,
    /// so a crash in between leaves the previous complete checkpoint in force.
    pub fn save_checkpoint(&mut self) -> Result<()> {
        let dir = self.ckpt_dir();
        std::fs::create_dir_all(&dir)?;
        let step = self.counters.env_steps;
        let mut meta = BTreeMap::new();
        meta.insert("env_steps".to_string(), step.to_string());
        meta.insert("config".to_string(), self.cfg.name.clone());
        checkpoint::save(
            &mut self.store,
            &dir.join(format!("model-{step}.safetensors")),
            &meta,
        )?;
        checkpoint::write_atomic(
            &dir.join(format!("replay-{step}.bin")),
            &self.replay.to_bytes(),
        )?;
        self.save_mappo_pending(&dir, step)?;
        let st = SavedState {
            counters: self.counters.clone(),
            rng: self.rng.state(),
            act_rng: self.act_rng.state(),
            adapter: self.device.describe(),
        };
        checkpoint::fault_point("checkpoint.before_state", &dir.join("state.json"));
        checkpoint::write_atomic(
            &dir.join("state.json"),
            serde_json::to_string_pretty(&st).unwrap().as_bytes(),
        )?;
        // Older snapshots are superseded now that state.json names this one.
        for e in std::fs::read_dir(&dir)?.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let keep = name == "state.json"
                || name.ends_with(&format!("-{step}.safetensors"))
                || name.ends_with(&format!("-{step}.bin"));
            if !keep {
                let _ = std::fs::remove_file(e.path());
                checkpoint::fault_point("checkpoint.cleanup", &e.path());
            }
        }
        Ok(())
    }

    fn restore(&mut self) -> Result<()> {
        let dir = self.ckpt_dir();
        let err = |msg: String| TrainError::Resume {
            dir: self.out.display().to_string(),
            msg,
        };
        let text = std::fs::read_to_string(dir.join("state.json")).map_err(|e| {
            err(format!(
                "no checkpoint/state.json ({e}); was the run started with --checkpoint-every?"
            ))
        })?;
        let st: SavedState = serde_json::from_str(&text)
            .map_err(|e| err(format!("checkpoint/state.json is not valid: {e}")))?;
        let step = st.counters.env_steps;
        checkpoint::load(
            &mut self.store,
            &dir.join(format!("model-{step}.safetensors")),
        )?;
        let bytes = std::fs::read(dir.join(format!("replay-{step}.bin")))
            .map_err(|e| err(format!("checkpoint/replay-{step}.bin: {e}")))?;
        self.replay =
            ReplayBuffer::from_bytes(&bytes).map_err(|e| err(format!("replay-{step}.bin: {e}")))?;
        self.restore_mappo_pending(&dir, step)?;
        self.rng = Rng::from_state(st.rng);
        self.act_rng = Rng::from_state(st.act_rng);
        self.counters = st.counters;
        if st.adapter != self.device.describe() {
            eprintln!("note: checkpoint written on '{}', resuming on '{}': results may differ in the last bits", st.adapter, self.device.describe());
        }
        eprintln!("restored the checkpoint at env step {step}");
        Ok(())
    }

    /// Runs one episode in `env` with the current actor; returns (return, length, won) and pushes the
    /// transitions into the replay buffer when `record`.
    fn episode(&mut self, eval: bool) -> Result<(f32, usize, bool)> {
        let seed = if eval {
            self.counters.eval_rounds.wrapping_mul(7919)
                ^ 0x5EED_0000_0000
                ^ (self.cfg.env.seed << 20)
        } else {
            self.counters.episodes ^ (self.cfg.env.seed << 32)
        };
        let env: &mut dyn MultiAgentEnv = if eval {
            self.eval_env.as_mut()
        } else {
            self.env.as_mut()
        };
        let mut o = env.reset(seed)?;
        let mut prev = self.fresh_history();
        let (mut ret, mut len) = (0f32, 0usize);
        let greedy = eval && self.cfg.budget.eval_greedy;
        loop {
            let (acts, logp) = self.act_logp(&o.obs, &o.avail_actions, &mut prev, greedy)?;
            let env: &mut dyn MultiAgentEnv = if eval {
                self.eval_env.as_mut()
            } else {
                self.env.as_mut()
            };
            let s = env.step(&acts)?;
            ret += s.reward;
            len += 1;
            if !eval {
                let terminated = s.terminated || (s.truncated && self.cfg.env.time_limit_as_done);
                self.replay.push(&Transition {
                    obs: &o.obs,
                    avail: &o.avail_actions,
                    actions: &acts,
                    state: &[],
                    reward: s.reward,
                    terminated,
                    truncated: s.truncated && !terminated,
                });
                if self.mappo.is_some() {
                    // The bootstrap of a truncated episode: the stacked observation after its last step.
                    let boot_obs = (s.truncated && !terminated)
                        .then(|| self.stack_next(&prev, &s.observation.obs));
                    self.mappo_pending.push(PendingStep { logp, boot_obs });
                    let extra = self.mappo_pending.len().saturating_sub(self.ppo.samples);
                    self.mappo_pending.drain(..extra);
                }
                self.counters.env_steps += 1;
                self.counters.steps_since_train += 1;
            }
            if s.terminated || s.truncated {
                return Ok((ret, len, s.info.won));
            }
            o = s.observation;
        }
    }

    fn log_mut(&mut self) -> Result<&mut Logger> {
        self.logger.as_mut().ok_or_else(|| {
            TrainError::Unsupported("this run was loaded to act only; it cannot train".into())
        })
    }

    /// Evaluation episodes with the current policy (sampled actions, or greedy), without logging.
    pub fn evaluate_episodes(&mut self, episodes: usize, greedy: bool) -> Result<EvalRecord> {
        let keep = self.cfg.budget.eval_greedy;
        self.cfg.budget.eval_greedy = greedy;
        let mut rec = EvalRecord {
            step: self.counters.env_steps,
            returns: vec![],
            wins: vec![],
        };
        for _ in 0..episodes {
            let (r, _, w) = self.episode(true)?;
            self.counters.eval_rounds += 1;
            rec.returns.push(r as f64);
            rec.wins.push(w);
        }
        self.cfg.budget.eval_greedy = keep;
        Ok(rec)
    }

    /// Actions for one step from the policy on reconstructed observations; `prev` holds each agent's
    /// earlier reconstructions (`[N, (F-1) * obs_dim]`, oldest first) and is advanced in place.
    pub fn act(
        &mut self,
        obs: &[f32],
        avail: &[f32],
        prev: &mut Vec<f32>,
        greedy: bool,
    ) -> Result<Vec<u32>> {
        Ok(self.act_logp(obs, avail, prev, greedy)?.0)
    }

    /// `act`, with each agent's log-probability of its actions (summed over its action tokens, in f64,
    /// under the acting head: masked logits or the Gaussian density at the binned action's level), the
    /// quantity PPO's graph computes for the same policy (`Actor::log_prob_entropy`).
    pub fn act_logp(
        &mut self,
        obs: &[f32],
        avail: &[f32],
        prev: &mut Vec<f32>,
        greedy: bool,
    ) -> Result<(Vec<u32>, Vec<f32>)> {
        let (n, od, a, f) = (
            self.spec.n_agents,
            self.spec.obs_dim,
            self.spec.n_actions,
            self.ad.frame_stack,
        );
        let x = &self.policy.exe;
        x.set_input_f32("obs", obs)?;
        x.set_input_f32("avail", avail)?;
        if f > 1 {
            x.set_input_f32("prev", prev)?;
        }
        x.run()?;
        let mut outs = self.policy.head.clone();
        outs.push(self.policy.recon);
        let mut out = x.read(&outs)?;
        // A diverged policy (or world model, whose reconstructions it reads) must stop the run with a
        // clear error rather than act on NaNs.
        if let Some(&v) = out.iter().flatten().find(|v| !v.is_finite()) {
            self.check("the policy's outputs while acting", v)?;
        }
        let recon = out.pop().unwrap();
        let head = HeadValues::new(self.ad.policy, &out);
        let dims = self.ad.action_dims;
        let (acts, _) = head.sample(avail, a, dims, greedy, &mut self.act_rng);
        let logp = agent_log_probs(&head, avail, a, dims, &acts);
        if f > 1 {
            let mut next = Vec::with_capacity(prev.len());
            for ag in 0..n {
                let row = &prev[ag * (f - 1) * od..(ag + 1) * (f - 1) * od];
                next.extend_from_slice(&row[od..]);
                next.extend_from_slice(&recon[ag * od..(ag + 1) * od]);
            }
            *prev = next;
        }
        Ok((acts, logp))
    }

    /// The stacked input `[N, F * od]` after a step: each agent's `prev` row (advanced past the step)
    /// followed by its next observation.
    fn stack_next(&self, prev: &[f32], next_obs: &[f32]) -> Vec<f32> {
        let (n, od, f) = (self.spec.n_agents, self.spec.obs_dim, self.ad.frame_stack);
        let p = (f - 1) * od;
        let mut out = Vec::with_capacity(n * f * od);
        for ag in 0..n {
            out.extend_from_slice(&prev[ag * p..(ag + 1) * p]);
            out.extend_from_slice(&next_obs[ag * od..(ag + 1) * od]);
        }
        out
    }

    /// One batch of imagined rollouts from replay start states, with returns computed (diagnostics: read
    /// `imag.r_*` from the store afterwards).
    pub fn imagine_once(&mut self, sampling: Sampling) -> Result<f32> {
        let (n, od) = (self.spec.n_agents, self.spec.obs_dim);
        let ic = self.cfg.imagination.clone();
        let sb =
            self.replay
                .sample_starts(&mut self.rng, ic.n_rollouts, self.ad.frame_stack, sampling);
        let Some((im, ret_exe)) = self.imag.as_ref() else {
            return Err(TrainError::Unsupported(
                "this run has no world model".into(),
            ));
        };
        // [M, F, N, od] -> [M*N, F, od]; [M, F] -> [M*N, F]
        let (m, f) = (sb.count, sb.frame_stack);
        let mut frames = vec![0f32; m * n * f * od];
        let mut fv = vec![0f32; m * n * f];
        for s in 0..m {
            for fi in 0..f {
                for ag in 0..n {
                    let src = ((s * f + fi) * n + ag) * od;
                    let dst = ((s * n + ag) * f + fi) * od;
                    frames[dst..dst + od].copy_from_slice(&sb.frames[src..src + od]);
                    fv[(s * n + ag) * f + fi] = sb.frame_valid[s * f + fi];
                }
            }
        }
        im.rollout(&frames, &fv, &sb.avail)?;
        ret_exe.run()?;
        Ok(ret_exe.read_one(ret_exe.outputs()[0])?[0])
    }

    /// Diagnostic: `rounds` of imagination + PPO on the current world model, returning per round the mean
    /// imagined reward per step and the mean lambda-return (both should rise if PPO exploits the model).
    pub fn improve_in_imagination(&mut self, rounds: usize) -> Result<Vec<(f32, f32)>> {
        let mut out = vec![];
        for _ in 0..rounds {
            let r = self.imagine_once(Sampling::Uniform)?;
            let id = self.store.id("imag.r_returns").unwrap();
            let rets = self.store.read_f32(id)?;
            out.push((r, rets.iter().sum::<f32>() / rets.len() as f32));
            self.ppo.update(&self.ppo_cfg, &mut self.rng)?;
        }
        Ok(out)
    }

    /// Zeroed frame history for `act` at an episode start.
    pub fn fresh_history(&self) -> Vec<f32> {
        vec![0.0; self.spec.n_agents * (self.ad.frame_stack - 1) * self.spec.obs_dim]
    }

    fn check(&self, what: &str, v: f32) -> Result<()> {
        if !v.is_finite() {
            return Err(TrainError::NonFinite {
                what: what.into(),
                value: v,
                step: self.counters.env_steps,
                dir: self.ckpt_dir().display().to_string(),
            });
        }
        Ok(())
    }

    fn log_stats(&mut self, names_: &[&str], values: &[f32]) -> Result<()> {
        let step = self.counters.env_steps;
        for (n, &v) in names_.iter().zip(values) {
            self.check(n, v)?;
            if let Some(l) = self.logger.as_mut() {
                l.scalar(step, n, v as f64)?;
            }
        }
        Ok(())
    }

    /// One training iteration of the configured algorithm.
    fn train_iteration(&mut self, times: &mut PhaseTimes) -> Result<()> {
        self.counters.iterations += 1;
        let it = self.counters.iterations as usize;
        let lc = self.cfg.train_loop.clone();
        let (n, od, a) = (self.spec.n_agents, self.spec.obs_dim, self.spec.n_actions);
        let dims = self.ad.action_dims;
        if self.tok.is_none() {
            return self.mappo_iteration(times);
        }
        // Tokenizer.
        let t0 = Instant::now();
        let mut last = vec![];
        let tok_steps = if self.tok_step.is_some() {
            lc.tokenizer_steps_per_iter
        } else {
            0
        };
        for _ in 0..tok_steps {
            let ts = self.tok_step.as_ref().unwrap();
            let rows = self.cfg.tokenizer.batch;
            let idx: Vec<usize> = (0..rows)
                .map(|_| self.rng.below(self.replay.len()))
                .collect();
            let mut obs = Vec::with_capacity(rows * n * od);
            for &i in &idx {
                obs.extend_from_slice(self.replay.obs(i));
            }
            ts.exe.set_input_f32("obs", &obs)?;
            ts.exe.run()?;
            last = vec![ts.exe.read(&ts.stats)?];
        }
        if let Some(v) = last.first() {
            let vals: Vec<f32> = v.iter().map(|x| x[0]).collect();
            let nm: Vec<&str> = TOKENIZER_STATS
                .iter()
                .map(|s| {
                    if *s == "losses/tokenizer_commit" {
                        names::TOKENIZER_COMMIT
                    } else {
                        s
                    }
                })
                .collect();
            self.log_stats(&nm, &vals)?;
        }
        times.tokenizer += t0.elapsed().as_secs_f64();
        // World model.
        if it > lc.wm_warmup_iters {
            let t0 = Instant::now();
            let mut last = None;
            for _ in 0..lc.wm_steps_per_iter {
                let ws = self.wm_step.as_ref().unwrap();
                let WindowShape {
                    batch: b, steps: l, ..
                } = ws.shape;
                let w = self
                    .replay
                    .sample_windows(&mut self.rng, b, l, Sampling::Uniform, false);
                let wt = crate::world_model::train::window_targets(&w, n, od, a, dims);
                let seg = token_segments(&w.segment, b, self.wm_sequences, l, self.step_tokens);
                let x = &ws.exe;
                x.set_input_f32("obs", &wt.obs)?;
                x.set_input_u32("actions", &wt.actions)?;
                x.set_input_f32("rewards", &w.reward)?;
                if let RewardLoss::HlGauss {
                    bins,
                    low,
                    high,
                    sigma_bins,
                } = self.reward_loss
                {
                    let t: Vec<f32> = w
                        .reward
                        .iter()
                        .flat_map(|&r| {
                            crate::world_model::reward::hl_gauss_target(
                                r, bins, low, high, sigma_bins,
                            )
                        })
                        .collect();
                    x.set_input_f32("reward_target", &t)?;
                }
                x.set_input_f32("dones", &wt.dones)?;
                x.set_input_f32("avail_next", &wt.avail_next)?;
                x.set_input_f32("avail_valid", &wt.avail_valid)?;
                x.set_input_f32("valid", &w.valid)?;
                x.set_input_f32("next_valid", &wt.next_valid)?;
                x.set_input_u32("segments", &seg)?;
                x.run()?;
                last = Some(x.read(&ws.stats)?);
            }
            if let Some(v) = last {
                let vals: Vec<f32> = v.iter().map(|x| x[0]).collect();
                self.log_stats(&WORLD_MODEL_STATS, &vals)?;
            }
            times.world_model += t0.elapsed().as_secs_f64();
        }
        // Imagination + PPO.
        if it > lc.actor_warmup_iters {
            let ic = self.cfg.imagination.clone();
            let sampling: Sampling = ic.start_sampling.parse().unwrap_or(Sampling::Uniform);
            let mut stats = vec![];
            let mut imagined = 0.0;
            for _ in 0..ic.rollouts_per_iter {
                let t0 = Instant::now();
                imagined = self.imagine_once(sampling)?;
                times.imagination += t0.elapsed().as_secs_f64();
                let t0 = Instant::now();
                stats = self.ppo.update(&self.ppo_cfg, &mut self.rng)?;
                times.ppo += t0.elapsed().as_secs_f64();
            }
            self.log_stats(&crate::agent::ppo::PPO_STATS, &stats)?;
            self.log_stats(&[names::IMAGINED_RETURN], &[imagined])?;
        }
        Ok(())
    }

    /// Model-free MAPPO on the last `train_every` real steps (the same actor, critic and PPO graph).
    ///
    /// The policy has not changed since those steps were acted (an iteration needs `train_every` new
    /// steps and only iterations update it), so the acting log-probs kept in `mappo_pending` are PPO's old
    /// log-probs. Returns and normalized advantages are computed on the GPU (`MappoReturns`); what stays
    /// on the host is gathering the batch from the replay buffer and the masks.
    fn mappo_iteration(&mut self, times: &mut PhaseTimes) -> Result<()> {
        let t0 = Instant::now();
        let (n, od, a, f) = (
            self.spec.n_agents,
            self.spec.obs_dim,
            self.spec.n_actions,
            self.ad.frame_stack,
        );
        let dims = self.ad.action_dims;
        let samples = self.ppo.samples;
        let end = self.replay.len();
        let start = end - samples;
        let inp = self.ad.input_dim();
        // Stacked raw observations per step (zero before the episode start), plus one step for bootstrap.
        let stacked = |rb: &ReplayBuffer, i: usize| -> Vec<f32> {
            let mut frames: Vec<Vec<f32>> = vec![];
            let mut j = i;
            for _ in 0..f {
                frames.push(rb.obs(j).to_vec());
                if rb.is_first(j) || j == 0 {
                    break;
                }
                j -= 1;
            }
            while frames.len() < f {
                frames.push(vec![0.0; n * od]);
            }
            frames.reverse();
            let mut out = Vec::with_capacity(n * inp);
            for ag in 0..n {
                for fr in &frames {
                    out.extend_from_slice(&fr[ag * od..(ag + 1) * od]);
                }
            }
            out
        };
        let mut obs = Vec::with_capacity((samples + 1) * n * inp);
        for i in start..end {
            obs.extend(stacked(&self.replay, i));
        }
        // Row `samples` is read only if the last step did not end an episode, which cannot happen:
        // iterations start right after an episode ends.
        obs.extend(stacked(&self.replay, end - 1));
        // The pending records of the batch's steps; a run resumed from a checkpoint written without them
        // lacks the first `missing`.
        let have = self.mappo_pending.len().min(samples);
        let missing = samples - have;
        let pending = &self.mappo_pending[self.mappo_pending.len() - have..];
        let mut rew = vec![0f32; samples * n];
        let mut cont = vec![0f32; samples * n];
        let mut trunc = vec![0f32; samples * n];
        let mut boot_obs = vec![0f32; samples * n * inp];
        let mut avail = Vec::with_capacity(samples * n * a);
        let mut acts = Vec::with_capacity(samples * n * dims);
        for (k, i) in (start..end).enumerate() {
            let (done, cut) = (self.replay.terminated(i), self.replay.truncated(i));
            for ag in 0..n {
                rew[k * n + ag] = self.replay.reward(i);
                cont[k * n + ag] = (!done && !cut) as u8 as f32;
                trunc[k * n + ag] = cut as u8 as f32;
            }
            if cut {
                let row = &mut boot_obs[k * n * inp..(k + 1) * n * inp];
                match k
                    .checked_sub(missing)
                    .and_then(|p| pending[p].boot_obs.as_ref())
                {
                    Some(b) => row.copy_from_slice(b),
                    // No record (see above): the step's own observation stands in.
                    None => row.copy_from_slice(&obs[k * n * inp..(k + 1) * n * inp]),
                }
            }
            avail.extend(self.replay.avail(i));
            acts.extend_from_slice(self.replay.actions(i));
        }
        let mut old_logp = if missing > 0 {
            self.old_logp(
                &obs[..missing * n * inp],
                &avail[..missing * n * a],
                &acts[..missing * n * dims],
            )?
        } else {
            Vec::with_capacity(samples * n)
        };
        for p in pending {
            old_logp.extend_from_slice(&p.logp);
        }
        self.mappo_pending.clear();
        if cfg!(debug_assertions) && missing == 0 {
            // Debug builds (the tests' binary) check that the kept acting log-probs are what the policy graph
            // gives for the batch (bit for bit on llvmpipe; a tolerance for other adapters' reductions).
            let re = self.old_logp(&obs[..samples * n * inp], &avail, &acts)?;
            let ok = re
                .iter()
                .zip(&old_logp)
                .all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + y.abs()));
            assert!(
                ok,
                "MAPPO: the acting log-probs differ from the policy graph's for the batch"
            );
        }
        let m = self.mappo.as_ref().unwrap();
        let x = &m.exe;
        x.set_input_f32("obs", &obs)?;
        x.set_input_f32("boot_obs", &boot_obs)?;
        x.set_input_f32("rewards", &rew)?;
        x.set_input_f32("cont", &cont)?;
        x.set_input_f32("truncated", &trunc)?;
        x.run()?;
        let mut out = x.read(&[m.returns, m.advantages])?;
        let (adv, ret) = (out.pop().unwrap(), out.pop().unwrap());
        let x = &self.ppo.exe;
        x.set_input_f32("obs", &obs[..samples * n * inp])?;
        x.set_input_f32("avail", &avail)?;
        x.set_input_u32("actions", &acts)?;
        x.set_input_f32("old_logp", &old_logp)?;
        x.set_input_f32("advantages", &adv)?;
        x.set_input_f32("returns", &ret)?;
        let stats = self.ppo.update(&self.ppo_cfg, &mut self.rng)?;
        times.ppo += t0.elapsed().as_secs_f64();
        self.log_stats(&crate::agent::ppo::PPO_STATS, &stats)
    }

    /// Per-agent log-probabilities (summed over the agent's action tokens) of `acts [samples, N*D]`,
    /// recomputed with the policy graph row by row: only for steps acted before a resume from a
    /// checkpoint that did not keep the acting log-probs. Equal to `act_logp`'s for the same parameters.
    fn old_logp(&self, obs: &[f32], avail: &[f32], acts: &[u32]) -> Result<Vec<f32>> {
        let (n, a, od, f, dims) = (
            self.spec.n_agents,
            self.spec.n_actions,
            self.spec.obs_dim,
            self.ad.frame_stack,
            self.ad.action_dims,
        );
        let inp = self.ad.input_dim();
        let mut out = Vec::with_capacity(acts.len() / dims);
        for k in 0..acts.len() / (n * dims) {
            let row = &obs[k * n * inp..(k + 1) * n * inp];
            let mut cur = Vec::with_capacity(n * od);
            let mut prev = Vec::with_capacity(n * (f - 1) * od);
            for ag in 0..n {
                let r = &row[ag * inp..(ag + 1) * inp];
                prev.extend_from_slice(&r[..(f - 1) * od]);
                cur.extend_from_slice(&r[(f - 1) * od..]);
            }
            let x = &self.policy.exe;
            x.set_input_f32("obs", &cur)?;
            x.set_input_f32("avail", &avail[k * n * a..(k + 1) * n * a])?;
            if f > 1 {
                x.set_input_f32("prev", &prev)?;
            }
            x.run()?;
            let head = x.read(&self.policy.head)?;
            let step_acts = &acts[k * n * dims..(k + 1) * n * dims];
            let step_avail = &avail[k * n * a..(k + 1) * n * a];
            let head = HeadValues::new(self.ad.policy, &head);
            out.extend(agent_log_probs(&head, step_avail, a, dims, step_acts));
        }
        Ok(out)
    }

    /// MAPPO: writes the pending records next to the checkpoint (`mappo-STEP.bin`; MARIE keeps none).
    fn save_mappo_pending(&self, dir: &Path, step: u64) -> Result<()> {
        if self.mappo.is_some() {
            let bytes = pending_to_bytes(&self.mappo_pending);
            checkpoint::write_atomic(&dir.join(format!("mappo-{step}.bin")), &bytes)?;
        }
        Ok(())
    }

    /// MAPPO: the pending records saved with the checkpoint at `step`, or none when it has no file (a
    /// checkpoint written before they were saved: the first iteration then recomputes old log-probs).
    fn restore_mappo_pending(&mut self, dir: &Path, step: u64) -> Result<()> {
        let path = dir.join(format!("mappo-{step}.bin"));
        self.mappo_pending = match std::fs::read(&path) {
            Ok(b) if self.mappo.is_some() => pending_from_bytes(
                &b,
                self.spec.n_agents,
                self.spec.n_agents * self.ad.input_dim(),
            )
            .ok_or_else(|| TrainError::Resume {
                dir: self.out.display().to_string(),
                msg: format!("{} is not valid", path.display()),
            })?,
            _ => vec![],
        };
        Ok(())
    }

    fn evaluate(&mut self) -> Result<EvalRecord> {
        let mut rec = EvalRecord {
            step: self.counters.env_steps,
            returns: vec![],
            wins: vec![],
        };
        for _ in 0..self.cfg.budget.eval_episodes {
            let (r, _, w) = self.episode(true)?;
            self.counters.eval_rounds += 1;
            rec.returns.push(r as f64);
            rec.wins.push(w);
        }
        if let Some(l) = self.logger.as_mut() {
            l.eval(rec.clone())?;
        }
        Ok(rec)
    }

    /// Runs until the step budget is spent (or `stop_after` env steps, for tests), then evaluates once more.
    pub fn run(&mut self, stop_after: Option<u64>) -> Result<PhaseTimes> {
        let mut times = PhaseTimes::default();
        let total = self.cfg.budget.total_env_steps;
        let lc = self.cfg.train_loop.clone();
        let mut last_win = f64::NAN;
        let mut last_ret;
        let sps_start = (Instant::now(), self.counters.env_steps);
        if self.counters.env_steps == 0 && self.counters.next_eval == 0 {
            let rec = self.evaluate()?;
            last_win = rec.win_rate();
            self.counters.next_eval = self.cfg.budget.eval_every.max(1);
        }
        while self.counters.env_steps < total {
            let t0 = Instant::now();
            let (ret, len, won) = self.episode(false)?;
            times.collect += t0.elapsed().as_secs_f64();
            self.counters.episodes += 1;
            last_ret = ret as f64;
            let step = self.counters.env_steps;
            let sps = (step - sps_start.1) as f64 / sps_start.0.elapsed().as_secs_f64().max(1e-9);
            self.log_mut()?.scalars(
                step,
                &[
                    (names::EPISODIC_RETURN, ret as f64),
                    (names::EPISODIC_LENGTH, len as f64),
                    (names::TRAIN_WIN_RATE, won as u8 as f64),
                ],
            )?;
            let ready = self.counters.steps_since_train >= lc.train_every
                && self.replay.len() as u64 >= lc.min_buffer.max(lc.train_every);
            if ready {
                self.counters.steps_since_train = 0;
                self.train_iteration(&mut times)?;
                self.log_mut()?.scalar(step, names::SPS, sps)?;
            }
            // Evaluation and checkpoints close the episode's iteration, so a resumed run starts cleanly
            // with the next episode.
            if step >= self.counters.next_eval {
                let rec = self.evaluate()?;
                last_win = rec.win_rate();
                while self.counters.next_eval <= step {
                    self.counters.next_eval += self.cfg.budget.eval_every.max(1);
                }
            }
            self.progress.tick(
                step,
                &[
                    ("win", last_win),
                    ("return", last_ret),
                    ("iter", self.counters.iterations as f64),
                ],
            );
            if self.cfg.budget.checkpoint_every > 0 && step >= self.counters.next_checkpoint {
                while self.counters.next_checkpoint <= step {
                    self.counters.next_checkpoint += self.cfg.budget.checkpoint_every;
                }
                self.log_mut()?.flush()?;
                self.save_checkpoint()?;
            }
            if stop_after.is_some_and(|s| step >= s) {
                self.log_mut()?.flush()?;
                return Ok(times);
            }
        }
        let rec = self.evaluate()?;
        self.log_mut()?.absolute_metrics(rec)?;
        self.log_mut()?.flush()?;
        // A final checkpoint, so `eval` and `render --checkpoint` can use a finished run.
        self.save_checkpoint()?;
        Ok(times)
    }
}

/// The env step a run directory's checkpoint was taken at.
fn saved_step(out: &Path) -> std::result::Result<u64, String> {
    let text = std::fs::read_to_string(out.join("checkpoint/state.json")).map_err(|e| {
        format!("no checkpoint/state.json ({e}); was the run started with --checkpoint-every?")
    })?;
    let st: SavedState = serde_json::from_str(&text)
        .map_err(|e| format!("checkpoint/state.json is not valid: {e}"))?;
    Ok(st.counters.env_steps)
}

/// AdamW with decoupled weight decay and global-norm clipping, from a config's f64 numbers.
fn clipped_adamw(lr: f64, weight_decay: f64, grad_clip: f64) -> AdamWConfig {
    AdamWConfig {
        lr: lr as f32,
        weight_decay: weight_decay as f32,
        max_grad_norm: Some(grad_clip as f32),
        ..Default::default()
    }
}

/// Lambda-returns and normalised advantages over a batch of imagined rollouts, into rollout state arrays.
/// Returns the executor (its one output: the mean imagined return per step) and the (advantages, returns) ids.
/// With value normalisation the rollout values (critic outputs) are denormalized first.
fn returns_graph(
    device: &Device,
    store: &mut ParamStore,
    im: &Imagination,
    cfg: &PpoConfig,
    adv_eps: f32,
) -> Result<(Executor, (crate::graph::ParamId, crate::graph::ParamId))> {
    let a = &im.arrays;
    let shp = store.meta(a.reward).shape.clone(); // [H, S, N]
    let (h, sn) = (shp[0], shp[1] * shp[2]);
    let adv_id = store.scratch("imag.r_advantages", Meta::f32(&shp))?;
    let ret_id = store.scratch("imag.r_returns", Meta::f32(&shp))?;
    let mut g = Graph::new();
    let r = g.param(store, a.reward);
    let r = g.reshape(r, &[h, sn])?;
    let d = g.param(store, a.discount);
    let d = g.reshape(d, &[h, sn])?;
    let v = g.param(store, a.values);
    let v = g.reshape(v, &[h + 1, sn])?;
    let v = ValueNorm::in_return_units(&mut g, store, cfg, v)?;
    let (ret, adv) = g.lambda_returns(r, v, d, cfg.gamma, cfg.lambda)?;
    let adv = g.normalize_advantages(adv, adv_eps)?;
    let (ap, rp) = (g.param(store, adv_id), g.param(store, ret_id));
    g.assign(ap, adv)?;
    g.assign(rp, ret)?;
    let mean_r = g.mean_all(r)?;
    let exe = Executor::compile(device, &g, store, &[mean_r])?;
    Ok((exe, (adv_id, ret_id)))
}

/// Per-agent log-probabilities of `acts [rows * D]`: each agent's token log-probs summed in f64.
fn agent_log_probs(
    head: &HeadValues,
    avail: &[f32],
    a: usize,
    dims: usize,
    acts: &[u32],
) -> Vec<f32> {
    let logp = head.token_log_probs(avail, a, dims, acts);
    logp.chunks(dims)
        .map(|c| c.iter().sum::<f64>() as f32)
        .collect()
}

/// What MAPPO keeps per real step beyond the replay buffer, from acting to the next training iteration.
#[derive(Clone, Debug, PartialEq)]
struct PendingStep {
    /// The acting policy's log-probability of each agent's actions `[N]` (PPO's old log-probs).
    logp: Vec<f32>,
    /// At a time-limit truncation, the stacked observation after the step `[N * in]` (the value bootstrap).
    boot_obs: Option<Vec<f32>>,
}

/// `u64` count, then per record: `logp` f32s, a `u8` flag, the bootstrap f32s when flagged (little endian).
fn pending_to_bytes(p: &[PendingStep]) -> Vec<u8> {
    let mut out = (p.len() as u64).to_le_bytes().to_vec();
    for s in p {
        s.logp.iter().for_each(|x| out.extend(x.to_le_bytes()));
        out.push(s.boot_obs.is_some() as u8);
        if let Some(b) = &s.boot_obs {
            b.iter().for_each(|x| out.extend(x.to_le_bytes()));
        }
    }
    out
}

fn pending_from_bytes(b: &[u8], n: usize, boot_len: usize) -> Option<Vec<PendingStep>> {
    let mut pos = 0;
    let mut take = |len: usize| -> Option<&[u8]> {
        let s = b.get(pos..pos + len)?;
        pos += len;
        Some(s)
    };
    let f32s = |s: &[u8]| -> Vec<f32> {
        s.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let count = u64::from_le_bytes(take(8)?.try_into().ok()?) as usize;
    let mut out = Vec::with_capacity(count.min(1 << 20));
    for _ in 0..count {
        let logp = f32s(take(4 * n)?);
        let boot_obs = match take(1)?[0] {
            0 => None,
            1 => Some(f32s(take(4 * boot_len)?)),
            _ => return None,
        };
        out.push(PendingStep { logp, boot_obs });
    }
    (pos == b.len()).then_some(out)
}

/// MAPPO's returns graph: the critic on a batch of real steps' stacked observations `obs [samples + 1,
/// N, in]` and on the bootstrap observations `boot_obs [samples, N, in]` (the observation after a step
/// the time limit truncated; other rows are unused), values in returns' units (denormalized with value
/// normalisation), then `episode_lambda_returns` with inputs `rewards`, `cont`, `truncated [samples, N]`.
struct MappoReturns {
    exe: Executor,
    returns: Tensor,
    advantages: Tensor,
}

impl MappoReturns {
    fn build(
        device: &Device,
        store: &mut ParamStore,
        critic: &Critic,
        ad: &AgentDims,
        samples: usize,
        cfg: &PpoConfig,
        adv_eps: f32,
    ) -> Result<MappoReturns> {
        let (n, inp) = (ad.n_agents, ad.input_dim());
        let mut g = Graph::new();
        let obs = g.input_f32("obs", &[samples + 1, n, inp])?;
        let boot_obs = g.input_f32("boot_obs", &[samples, n, inp])?;
        let rewards = g.input_f32("rewards", &[samples, n])?;
        let cont = g.input_f32("cont", &[samples, n])?;
        let trunc = g.input_f32("truncated", &[samples, n])?;
        let v = critic.values(&mut g, store, obs)?;
        let v = ValueNorm::in_return_units(&mut g, store, cfg, v)?;
        let vb = critic.values(&mut g, store, boot_obs)?;
        let vb = ValueNorm::in_return_units(&mut g, store, cfg, vb)?;
        let (returns, advantages) =
            episode_lambda_returns(&mut g, rewards, v, vb, cont, trunc, cfg, adv_eps)?;
        let exe = Executor::compile(device, &g, store, &[returns, advantages])?;
        Ok(MappoReturns {
            exe,
            returns,
            advantages,
        })
    }
}
