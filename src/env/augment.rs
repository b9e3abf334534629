//! Observation extras some maps need: each agent's one-hot id and its own last action, appended to its
//! local observation (MARIE's paper does this on SMAC 2c_vs_64zg, whose 70 actions make a stacked history
//! too wide; pymarl's `obs_agent_id` / `obs_last_action`). Agent `i`'s observation becomes
//! `[obs_i, onehot(i, n_agents) if agent_id, onehot(a_i of the previous step, n_actions) if last_action]`;
//! the last action is all zeros right after a reset. The global state is unchanged.

use super::{ActionSpace, EnvError, EnvSpec, MultiAgentEnv, Observation, Step};

pub struct ObsAugment {
    inner: Box<dyn MultiAgentEnv>,
    spec: EnvSpec,
    agent_id: bool,
    last_action: bool,
    /// The previous step's action of every agent, `None` right after a reset.
    last: Option<Vec<u32>>,
}

impl ObsAugment {
    /// `last_action` needs one discrete action per agent (a one-hot over 256 bins per continuous dimension
    /// would dwarf the observation, and the paper uses it on SMAC only).
    pub fn new(
        inner: Box<dyn MultiAgentEnv>,
        agent_id: bool,
        last_action: bool,
    ) -> Result<ObsAugment, EnvError> {
        let base = inner.spec().clone();
        if last_action && (base.action_space != ActionSpace::Discrete || base.action_dims != 1) {
            return Err(EnvError::BadArgument(format!(
                "observing the last action needs one discrete action per agent; '{}' has {} tokens of {:?} \
                 actions per agent: set env.obs_last_action = false",
                base.name, base.action_dims, base.action_space
            )));
        }
        let mut spec = base.clone();
        spec.obs_dim +=
            if agent_id { base.n_agents } else { 0 } + if last_action { base.n_actions } else { 0 };
        Ok(ObsAugment {
            inner,
            spec,
            agent_id,
            last_action,
            last: None,
        })
    }

    fn augment(&self, mut ob: Observation) -> Observation {
        let (n, od, a) = (
            self.spec.n_agents,
            self.inner.spec().obs_dim,
            self.spec.n_actions,
        );
        let mut out = Vec::with_capacity(n * self.spec.obs_dim);
        for i in 0..n {
            out.extend_from_slice(&ob.obs[i * od..(i + 1) * od]);
            if self.agent_id {
                out.extend((0..n).map(|j| if j == i { 1.0 } else { 0.0 }));
            }
            if self.last_action {
                let prev = self.last.as_ref().map(|l| l[i] as usize);
                out.extend((0..a).map(|j| if prev == Some(j) { 1.0 } else { 0.0 }));
            }
        }
        ob.obs = out;
        ob
    }
}

impl MultiAgentEnv for ObsAugment {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        let ob = self.inner.reset(seed)?;
        self.last = None;
        Ok(self.augment(ob))
    }

    fn step(&mut self, actions: &[u32]) -> Result<Step, EnvError> {
        let mut st = self.inner.step(actions)?;
        self.last = Some(actions.to_vec());
        st.observation = self.augment(std::mem::take(&mut st.observation));
        Ok(st)
    }

    fn heuristic_actions(&mut self) -> Option<Vec<u32>> {
        self.inner.heuristic_actions()
    }
}
