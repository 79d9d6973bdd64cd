//! D2Q: Decorrelated Double Q-learning (Section 3 of the paper in `shared/paper/`), built on
//! TD3's twin critics, target networks and target policy smoothing.
//!
//! Per update, on a batch `(s, a, r, s', d)` (`d` = terminated):
//!
//! ```text
//! corr = mean_batch cosine(f_q1(s, a), f_q2(s, a))          Eq. (coveff): last-hidden-layer features
//! beta = corr, detached                                    Section 3.2 ("we set beta = corr")
//! Q(s, a) = q1(s, a) - beta (q2(s, a) - E[q2(s, a)])        Eq. (dqlearning)
//! a'  = clip(pi'(s') + clip(eps, -c, c), -1, 1)             target policy smoothing, as TD3
//! y   = r + gamma (1 - d) min(Q'(s', a'), q2'(s', a'))      Eq. (tgtvalue), Q' from the target critics
//! L   = MSE(q1(s, a), y) + MSE(q2(s, a), y) + lambda corr^2  Eq. (qdloss)
//! every `policy_delay` updates:
//!   L_pi = -mean(Q(s, pi(s)))                              Algorithm 1: the actor maximises Q
//!   theta' <- tau theta + (1 - tau) theta'                 actor and both critics
//! ```
//!
//! `E[q2(s, a)]` is estimated by the target critic `q2'(s, a)` by default, as the paper does in
//! its experiments (Section 3.1). On the target side that makes the control variate vanish:
//! `Q'(s', a') = q1' - beta (q2' - q2') = q1'`, so `y` is TD3's clipped double-Q target; the
//! control variate stays active in the actor objective, where `q2(s, pi(s))` (online) and
//! `q2'(s, pi(s))` (target) differ. The `expectation` knob offers two other estimators, a batch
//! mean and a running mean, under which it is active on both sides.
//!
//! Both losses are differentiated by hand at the networks' outputs ([`critic_loss_gradient`],
//! [`correlation_with_gradient`], and the actor objective's weights in `update`), checked
//! against autograd in the tests; the networks' own backward passes do the rest.
//!
//! Every choice the ablations need is a config field ([`D2qConfig`]); with `lambda = 0`,
//! `beta = "zero"`, `target_min = "q1-q2"` and `actor_objective = "q1"` D2Q is TD3 exactly.

use d2q_framework::checkpoint::State;
use d2q_framework::config::{check_bounds, to_table, Bound};
use d2q_framework::critic::CriticOutput;
use d2q_framework::{AgentContext, Batch, ConfigError, Metrics, PassKind};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use tch::{Kind, Reduction, Tensor};

use crate::actor_critic::{ActorCriticAgent, UpdateRule};
use crate::algorithm_plugin::algorithm_plugin;
use crate::hyperparameters::{ActorCriticConfig, NameOrNumber, TwinDelayedConfig};
use crate::networks::{self, gaussian_tensor, ActorPass, CriticNetworks};
use crate::td3::smoothed_target_action;

/// How `beta`, the control-variate coefficient of Eq. (dqlearning), is set.
#[derive(Clone, Debug, PartialEq)]
pub enum Beta {
    /// `beta = corr(q1, q2)` of the batch, detached (Section 3.2; the paper's choice).
    Corr,
    /// `beta = cov(q1, q2) / var(q1)` over the batch, detached: the control-variate optimum as
    /// the paper writes it (Section 3.2). Not clipped, so it can leave [0, 1].
    Cov,
    /// `beta = 0`: no control variate, `Q = q1`.
    Zero,
    /// A fixed number in [0, 1].
    Fixed(f64),
}

impl Serialize for Beta {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        match self {
            Beta::Corr => serializer.serialize_str("corr"),
            Beta::Cov => serializer.serialize_str("cov"),
            Beta::Zero => serializer.serialize_str("zero"),
            Beta::Fixed(value) => serializer.serialize_f64(*value),
        }
    }
}

impl<'de> Deserialize<'de> for Beta {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let expected = "\"corr\", \"cov\", \"zero\" or a number in [0, 1]";
        match NameOrNumber::deserialize(deserializer, expected)? {
            NameOrNumber::Name(name) => match name.as_str() {
                "corr" => Ok(Beta::Corr),
                "cov" => Ok(Beta::Cov),
                "zero" => Ok(Beta::Zero),
                other => Err(serde::de::Error::custom(format!("unknown beta `{other}`, expected {expected}"))),
            },
            NameOrNumber::Number(value) => Ok(Beta::Fixed(value)),
        }
    }
}

/// How `E[q2(s, a)]` in Eq. (dqlearning) is estimated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Expectation {
    /// The target critic at the same point, `q2'(s, a)` (the paper's experiments).
    #[serde(rename = "target")]
    Target,
    /// The mean of `q2` over the batch, detached.
    #[serde(rename = "batch-mean")]
    BatchMean,
    /// An exponential running mean of the batch means of `q2(s, a)`, rate `running_mean_rate`.
    #[serde(rename = "running-mean")]
    RunningMean,
}

/// What `corr(q1, q2)` in Eq. (qdloss) measures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum CorrFeatures {
    /// Cosine similarity of the critics' last-hidden-layer features for the same `(s, a)`,
    /// averaged over the batch (Section 3.2, Eq. (coveff)).
    #[serde(rename = "last-hidden")]
    LastHidden,
    /// Pearson correlation of the two critics' Q values over the batch.
    #[serde(rename = "q-values")]
    QValues,
}

/// What the actor maximises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ActorObjective {
    /// `Q(s, pi(s))` of Eq. (dqlearning) (Algorithm 1).
    #[serde(rename = "Q")]
    Q,
    /// `q1(s, pi(s))`, as TD3.
    #[serde(rename = "q1")]
    Q1,
}

/// Which two values the target takes the minimum of.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum TargetMin {
    /// `min(Q'(s', a'), q2'(s', a'))`, Eq. (tgtvalue).
    #[serde(rename = "Q-q2")]
    QAndQ2,
    /// `min(q1'(s', a'), q2'(s', a'))`, TD3's clipped double Q.
    #[serde(rename = "q1-q2")]
    Q1AndQ2,
}

/// D2Q's hyperparameters (`[agent]`), defaults from the paper's Section 4.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct D2qConfig {
    /// `hidden`, `critic`, `lr`, `batch_size`, `buffer_size`, `replay_buffer`, `precision`,
    /// `gamma`, `tau`, `exploration_noise`. The paper says it uses "the same networks as TD3",
    /// which are 400-300 (its text also writes [400, 300, 300]).
    #[serde(flatten)]
    pub common: ActorCriticConfig,
    /// `policy_noise`, `noise_clip`, `policy_delay`. `policy_delay` stays TD3's 2: the paper is
    /// silent, and it builds on TD3 (its networks, target smoothing and baselines); Algorithm 1
    /// is a summary that omits the smoothing noise too, so it is not read as a schedule. Set 1
    /// for Algorithm 1 literally.
    #[serde(flatten)]
    pub twin_delayed: TwinDelayedConfig,
    /// `lambda`, weight of the decorrelation term in Eq. (qdloss). Default 2 (paper), >= 0.
    pub lambda: f64,
    /// `beta` of Eq. (dqlearning): "corr" (default), "cov", "zero" or a number in [0, 1].
    pub beta: Beta,
    /// Estimator of `E[q2]`: "target" (default), "batch-mean" or "running-mean".
    pub expectation: Expectation,
    /// Rate of the running mean when `expectation = "running-mean"`. Default 0.005 (= tau).
    pub running_mean_rate: f64,
    /// What `corr` measures: "last-hidden" (default) or "q-values".
    pub corr_features: CorrFeatures,
    /// What the actor maximises: "Q" (default) or "q1".
    pub actor_objective: ActorObjective,
    /// The target's minimum: "Q-q2" (default) or "q1-q2".
    pub target_min: TargetMin,
}

impl Default for D2qConfig {
    fn default() -> Self {
        Self {
            common: ActorCriticConfig::default(),
            twin_delayed: TwinDelayedConfig::default(),
            lambda: 2.0,
            beta: Beta::Corr,
            expectation: Expectation::Target,
            running_mean_rate: 0.005,
            corr_features: CorrFeatures::LastHidden,
            actor_objective: ActorObjective::Q,
            target_min: TargetMin::QAndQ2,
        }
    }
}

impl D2qConfig {
    /// The ranges of D2Q's own numeric keys (a `beta` given as a number: a fixed beta).
    pub const BOUNDS: [Bound; 3] =
        [Bound::non_negative("lambda"), Bound::interval("beta", 0.0, false, 1.0, false), Bound::interval("running_mean_rate", 0.0, true, 1.0, false)];

    /// Checks ranges and plugin names.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.common.validate()?;
        self.twin_delayed.validate()?;
        check_bounds(&to_table(self), &Self::BOUNDS)
    }
}

/// `corr(q1, q2)` of a batch, a scalar that carries gradient to both critics.
///
/// `LastHidden`: the batch mean of the per-sample cosine similarity of the features (Eq. (coveff)).
/// `QValues`: the Pearson correlation of the two Q columns over the batch.
pub fn correlation(kind: CorrFeatures, out1: &CriticOutput, out2: &CriticOutput) -> Tensor {
    match kind {
        CorrFeatures::LastHidden => Tensor::cosine_similarity(&out1.features, &out2.features, 1, 1e-8).mean(Kind::Float),
        CorrFeatures::QValues => {
            let d1 = &out1.q - out1.q.mean(Kind::Float);
            let d2 = &out2.q - out2.q.mean(Kind::Float);
            let cov = (&d1 * &d2).mean(Kind::Float);
            cov / ((d1.square().mean(Kind::Float) * d2.square().mean(Kind::Float)).sqrt() + 1e-8)
        }
    }
}

/// `eps` of the cosine similarity: a norm below it counts as `eps` (as in libtorch's
/// `cosine_similarity`).
const COSINE_EPS: f64 = 1e-8;

/// `corr` of [`correlation`] for the fused critics' outputs `out` (`[2, batch, ...]`), with its
/// gradient with respect to them: `(corr, dcorr/dq, dcorr/dfeatures)`, each gradient shaped as
/// its output, `None` where `corr` does not read it.
///
/// Why by hand: autograd through the cosine similarity of `[batch, 300]` features costs more
/// per update than the critics' own backward pass at bf16. For `LastHidden`, with
/// `n = max(|f|, eps)` and `u = f / n` per sample,
///
/// ```text
/// cos_i = u1_i . u2_i          corr = mean_i cos_i
/// dcorr/df1_i = (u2_i - cos_i u1_i) / (n1_i batch)        and symmetrically for f2
/// ```
///
/// For `QValues` (a scalar function of `2 x batch` values) autograd is cheap and does it.
pub fn correlation_with_gradient(kind: CorrFeatures, out: &CriticOutput) -> (Tensor, Option<Tensor>, Option<Tensor>) {
    match kind {
        CorrFeatures::LastHidden => {
            let (corr, grad) = d2q_framework::nn::cosine::mean_cosine_with_gradient(&out.features, COSINE_EPS);
            (corr, None, Some(grad))
        }
        CorrFeatures::QValues => {
            let q = out.q.detach().set_requires_grad(true);
            let leaf = CriticOutput { q: q.shallow_clone(), features: out.features.detach() };
            let corr = correlation(kind, &leaf.member(0), &leaf.member(1));
            let grad = Tensor::run_backward(&[&corr], &[&q], false, false).remove(0);
            (corr.detach(), Some(grad), None)
        }
    }
}

/// The gradient of Eq. (qdloss) with respect to the critics' outputs `out` (`[2, batch, ...]`),
/// given the target `y` and `corr` with its gradient from [`correlation_with_gradient`]:
///
/// ```text
/// dL/dq_m = 2 (q_m - y) / batch + 2 lambda corr dcorr/dq_m       dL/df = 2 lambda corr dcorr/df
/// ```
///
/// Returns `(dL/dq, dL/dfeatures)`.
pub fn critic_loss_gradient(
    out: &CriticOutput,
    y: &Tensor,
    corr: &Tensor,
    grad_corr: (Option<Tensor>, Option<Tensor>),
    lambda: f64,
) -> (Tensor, Option<Tensor>) {
    tch::no_grad(|| {
        let weight = corr * (2.0 * lambda);
        let mut grad_q = networks::mse_gradient(&out.q, y);
        if let Some(grad) = grad_corr.0 {
            grad_q = grad_q + grad * &weight;
        }
        (grad_q, grad_corr.1.map(|grad| grad * &weight))
    })
}

/// `beta` for a batch, as a detached scalar tensor (it carries no gradient).
pub fn beta_coefficient(beta: &Beta, corr: &Tensor, q1: &Tensor, q2: &Tensor) -> Tensor {
    let value = match beta {
        Beta::Corr => corr.detach(),
        Beta::Cov => {
            let d1 = q1 - q1.mean(Kind::Float);
            let d2 = q2 - q2.mean(Kind::Float);
            (&d1 * &d2).mean(Kind::Float) / (d1.square().mean(Kind::Float) + 1e-8)
        }
        Beta::Zero => Tensor::from(0f32),
        Beta::Fixed(b) => Tensor::from(*b as f32),
    };
    value.detach()
}

/// Eq. (dqlearning): `Q = q1 - beta (q2 - E[q2])`.
pub fn decorrelated_q(q1: &Tensor, q2: &Tensor, expected_q2: &Tensor, beta: &Tensor) -> Tensor {
    q1 - beta * (q2 - expected_q2)
}

/// Eq. (tgtvalue): `y = r + gamma (1 - d) min(Q', q2')`, or TD3's `min(q1', q2')`.
pub fn d2q_target(reward: &Tensor, terminated: &Tensor, next: &NextValues, target_min: TargetMin, gamma: f64) -> Tensor {
    let first = match target_min {
        TargetMin::QAndQ2 => &next.q,
        TargetMin::Q1AndQ2 => &next.q1,
    };
    reward + (1.0 - terminated) * gamma * first.minimum(&next.q2)
}

/// The target critics' values at `(s', a')`.
#[derive(Debug)]
pub struct NextValues {
    /// `q1'(s', a')`.
    pub q1: Tensor,
    /// `q2'(s', a')`.
    pub q2: Tensor,
    /// `Q'(s', a') = q1' - beta (q2' - E[q2'])`.
    pub q: Tensor,
}

/// The three terms of Eq. (qdloss).
#[derive(Debug)]
pub struct CriticLoss {
    /// `MSE(q1, y)`.
    pub q1: Tensor,
    /// `MSE(q2, y)`.
    pub q2: Tensor,
    /// `lambda corr^2`.
    pub decorrelation: Tensor,
}

impl CriticLoss {
    /// The terms for current values `q1`, `q2`, target `y` and batch correlation `corr`.
    pub fn new(q1: &Tensor, q2: &Tensor, y: &Tensor, corr: &Tensor, lambda: f64) -> Self {
        Self { q1: q1.mse_loss(y, Reduction::Mean), q2: q2.mse_loss(y, Reduction::Mean), decorrelation: corr.square() * lambda }
    }

    /// Their sum, the loss both critics minimise.
    pub fn total(&self) -> Tensor {
        &self.q1 + &self.q2 + &self.decorrelation
    }
}

/// D2Q's update rule, its hyperparameters and its one piece of state.
#[derive(Clone, Debug)]
pub struct D2qUpdate {
    config: D2qConfig,
    /// Running mean of `q2` for `expectation = "running-mean"`; `None` before the first batch.
    running_q2: Option<f64>,
}

/// The D2Q agent: actor, twin critics, their targets, two Adam optimizers.
pub type D2q = ActorCriticAgent<D2qUpdate>;

impl D2q {
    /// Builds the networks (initialised from torch's global generator: seed it first with
    /// `tch::manual_seed`) and copies them into the targets.
    pub fn new(ctx: &AgentContext, config: D2qConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        ActorCriticAgent::build(ctx, D2qUpdate { config, running_q2: None }, 2)
    }
}

impl D2qUpdate {
    /// `E[q2]` at points where the online critic gives `q2` and the target critic (evaluated
    /// lazily, only for `Expectation::Target`) gives `q2_target()`.
    fn expected_q2(&self, q2: &Tensor, q2_target: impl FnOnce() -> Tensor) -> Tensor {
        match self.config.expectation {
            Expectation::Target => q2_target(),
            Expectation::BatchMean => q2.mean(Kind::Float).detach(),
            Expectation::RunningMean => Tensor::from(self.running_q2.unwrap_or(0.0) as f32),
        }
    }

    /// Moves the running mean of `q2` towards this batch's, for `expectation = "running-mean"`
    /// only: it reads a value back to the host, a synchronisation on a GPU.
    fn track_running_q2(&mut self, q2: &Tensor) {
        if self.config.expectation == Expectation::RunningMean {
            let rate = self.config.running_mean_rate;
            let batch_mean = q2.mean(Kind::Float).double_value(&[]);
            self.running_q2 = Some(self.running_q2.map_or(batch_mean, |m| (1.0 - rate) * m + rate * batch_mean));
        }
    }
}

/// The target of Eq. (tgtvalue), from the target networks with TD3's smoothed target actions.
fn target_value(agent: &mut D2q, batch: &Batch, beta: &Tensor) -> Tensor {
    let c = &agent.rule.config;
    let noise = gaussian_tensor(&mut agent.rng, batch.obs.size()[0], agent.act_dim, c.twin_delayed.policy_noise, batch.obs.device());
    tch::no_grad(|| {
        let next_action = smoothed_target_action(&agent.actor.target.forward(&batch.next_obs), &noise, c.twin_delayed.noise_clip);
        let q_next = agent.critics.target.forward(&batch.next_obs, &next_action, agent.critics.pass(PassKind::Target)).q;
        let (q1_next, q2_next) = (q_next.get(0), q_next.get(1));
        // E[q2'(s', a')]: the target critic estimates itself here, so "target" gives Q' = q1'.
        let expected = agent.rule.expected_q2(&q2_next, || q2_next.shallow_clone());
        let q_next = decorrelated_q(&q1_next, &q2_next, &expected, beta);
        d2q_target(&batch.reward, &batch.terminated, &NextValues { q1: q1_next, q2: q2_next, q: q_next }, c.target_min, c.common.gamma)
    })
}

/// What the actor maximises on `pass` (Algorithm 1: `Q(s, pi(s))`, or TD3's `q1`), with its
/// gradient at the critics' outputs: `L_pi = -mean(objective)`, so each sample's value gets
/// `-weight / batch` for the weight it carries in the objective.
fn actor_objective<'a>(rule: &D2qUpdate, pass: &mut ActorPass<'a>, critics: &'a CriticNetworks, beta: &Tensor, obs: &Tensor) -> (Tensor, Vec<Tensor>) {
    let per_sample = |weight: f64| networks::negative_mean_gradient(weight, obs.size()[0], obs.device());
    match rule.config.actor_objective {
        ActorObjective::Q1 => (pass.critic(&*critics.online, 0..1, &critics.rng).q.get(0), vec![per_sample(1.0)]),
        ActorObjective::Q => {
            let q_pi = pass.critic(&*critics.online, 0..2, &critics.rng).q;
            let (q1_pi, q2_pi) = (q_pi.get(0), q_pi.get(1));
            // With "target", E[q2(s, pi(s))] = q2'(s, pi(s)): target weights stay fixed, the
            // gradient reaches the actor through the action.
            let expected = rule.expected_q2(&q2_pi, || pass.critic(&*critics.target, 1..2, &critics.rng).q.get(0));
            // Q = q1 - beta q2 + beta E: weights 1 and -beta for the online critics, and beta
            // for q2' when it is E (the other estimators are constants).
            let b = beta.double_value(&[]);
            let mut grad_q = vec![Tensor::cat(&[per_sample(1.0), per_sample(-b)], 0)];
            if rule.config.expectation == Expectation::Target {
                grad_q.push(per_sample(b));
            }
            (tch::no_grad(|| decorrelated_q(&q1_pi, &q2_pi, &expected, beta)), grad_q)
        }
    }
}

impl UpdateRule for D2qUpdate {
    fn common(&self) -> &ActorCriticConfig {
        &self.config.common
    }

    /// Algorithm 1, one iteration.
    fn update(agent: &mut D2q, batch: &Batch) -> Metrics {
        // Current estimates, their correlation and beta (Section 3.2). One pass of the fused
        // twin critics gives both, `[2, batch, ...]`.
        let pass = agent.critics.forward_for_step(&batch.obs, &batch.action);
        let (out1, out2) = (pass.out.member(0), pass.out.member(1));
        let (corr, grad_q_corr, grad_features_corr) = correlation_with_gradient(agent.rule.config.corr_features, &pass.out);
        let beta = beta_coefficient(&agent.rule.config.beta, &corr, &out1.q, &out2.q);
        agent.rule.track_running_q2(&out2.q);
        let y = target_value(agent, batch, &beta);

        // Q(s, a) for the log only. With the "target" estimator it takes a target-critic pass of
        // its own (about 5% of an update), so it is measured on the updates that step the actor
        // and averaged over those, as `actor_loss` is.
        let c = &agent.rule.config;
        let actor_update = agent.updates.is_multiple_of(c.twin_delayed.policy_delay);
        let q_value = (actor_update || c.expectation != Expectation::Target).then(|| {
            tch::no_grad(|| {
                let target_pass = agent.critics.pass(PassKind::Target);
                let expected = agent.rule.expected_q2(&out2.q, || agent.critics.target.forward_member(1, &batch.obs, &batch.action, target_pass).q);
                decorrelated_q(&out1.q, &out2.q, &expected, &beta).mean(Kind::Float)
            })
        });

        // Eq. (qdloss): both critics and the decorrelation penalty, one Adam step, differentiated
        // by hand.
        let loss = tch::no_grad(|| CriticLoss::new(&out1.q, &out2.q, &y, &corr, c.lambda));
        let critic_loss = loss.total();
        let (grad_q, grad_features) = critic_loss_gradient(&pass.out, &y, &corr, (grad_q_corr, grad_features_corr), c.lambda);
        agent.critics.step_with_gradients(pass, &grad_q, grad_features.as_ref());

        let means = tch::no_grad(|| [&out1.q, &out2.q, &y].map(|t| t.mean(Kind::Float)));
        let mut logged = vec![
            ("critic_loss", &critic_loss),
            ("q1_loss", &loss.q1),
            ("q2_loss", &loss.q2),
            ("decorrelation_loss", &loss.decorrelation),
            ("corr", &corr),
            ("beta", &beta),
            ("q1_mean", &means[0]),
            ("q2_mean", &means[1]),
            ("target_mean", &means[2]),
        ];
        logged.extend(q_value.as_ref().map(|q| ("Q_mean", q)));
        let mut metrics = networks::scalars(&logged);

        // Algorithm 1: the actor maximises Q(s, pi(s)); then the targets follow.
        if actor_update {
            let mut pass = agent.actor.forward_for_step(&batch.obs);
            let (objective, grad_q) = actor_objective(&agent.rule, &mut pass, &agent.critics, &beta, &batch.obs);
            let actor_loss = tch::no_grad(|| -objective.mean(Kind::Float));
            agent.actor.step_with_gradients(pass, &grad_q);
            agent.critics.soft_update(c.common.tau);
            agent.actor.soft_update(c.common.tau);
            metrics.push(("actor_loss", actor_loss.double_value(&[])));
        }
        metrics
    }

    /// `Q = q1 - beta (q2 - E[q2])` (Eq. (dqlearning)) at the given pairs, `beta` and `E[q2]` as
    /// an update computes them, over these pairs (with "corr", the features' cosine at them).
    fn values(agent: &D2q, obs: &Tensor, action: &Tensor) -> (Tensor, Option<[Tensor; 2]>) {
        let c = &agent.rule.config;
        let pass = agent.critics.pass(PassKind::Evaluation);
        let out = agent.critics.online.forward(obs, action, pass);
        let (out1, out2) = (out.member(0), out.member(1));
        let beta = beta_coefficient(&c.beta, &correlation(c.corr_features, &out1, &out2), &out1.q, &out2.q);
        let expected = agent.rule.expected_q2(&out2.q, || agent.critics.target.forward_member(1, obs, action, pass).q);
        (decorrelated_q(&out1.q, &out2.q, &expected, &beta), Some([out1.q, out2.q]))
    }

    fn checkpoint(&self, state: &mut State) {
        state.put_json("agent/running_q2", &self.running_q2);
    }

    fn restore(&mut self, state: &State) -> anyhow::Result<()> {
        self.running_q2 = state.json("agent/running_q2")?;
        Ok(())
    }
}

algorithm_plugin!(
    "d2q",
    D2qConfig,
    "D2Q (Decorrelated Double Q-learning): control-variate Q and decorrelated twin critics",
    critics: 2,
    bounds: [ActorCriticConfig::BOUNDS, TwinDelayedConfig::BOUNDS, D2qConfig::BOUNDS],
    precisions: ActorCriticConfig::resolve_precisions,
    build: D2q::new,
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::networks::{gaussian, NOISE_SEED};
    use crate::td3::{Td3, Td3Config};
    use crate::test_support::{changed, column, config, snapshot, tiny_batch, values};
    use d2q_framework::config::{parse_section, to_table};
    use d2q_framework::critic::{Critic, CriticSpec};
    use d2q_framework::layers::Precision;
    use d2q_framework::ActMode;
    use d2q_framework::Agent;
    use d2q_framework::MlpCritic;
    use rand::SeedableRng;
    use rand_pcg::Pcg64;
    use tch::nn::VarStore;
    use tch::Device;

    fn close(got: f64, want: f64) {
        assert!((got - want).abs() < 1e-5, "got {got}, want {want}");
    }

    fn close_all(got: &Tensor, want: &[f32]) {
        let got = values(got);
        assert_eq!(got.len(), want.len());
        assert!(got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-5), "got {got:?}, want {want:?}");
    }

    /// Two hand-set critics over 1-d states and actions with 2 hidden features:
    /// q1: f1 = (relu(s), relu(a)),     q1 = f1_0 + f1_1
    /// q2: f2 = (relu(s), relu(s + a)), q2 = 2 f2_0 + f2_1
    fn hand_set_critics(vs: &VarStore) -> (MlpCritic, MlpCritic) {
        let spec = CriticSpec { obs_dim: 1, act_dim: 1, hidden: vec![2], precision: Precision::F32 };
        let q1 = MlpCritic::new(&(vs.root() / "q1"), &spec);
        let q2 = MlpCritic::new(&(vs.root() / "q2"), &spec);
        let set = |name: &str, v: &[f32]| {
            let mut var = vs.variables()[name].shallow_clone();
            let shape = var.size();
            tch::no_grad(|| var.copy_(&Tensor::from_slice(v).view(shape.as_slice())));
        };
        set("q1.hidden.0.weight", &[1.0, 0.0, 0.0, 1.0]);
        set("q2.hidden.0.weight", &[1.0, 0.0, 1.0, 1.0]);
        set("q1.out.weight", &[1.0, 1.0]);
        set("q2.out.weight", &[2.0, 1.0]);
        for name in ["q1.hidden.0.bias", "q2.hidden.0.bias", "q1.out.bias", "q2.out.bias"] {
            let n = vs.variables()[name].numel();
            set(name, &vec![0.0; n]);
        }
        (q1, q2)
    }

    /// The 4-sample batch (s, a) = (1, 0), (0, 1), (1, 1), (2, 1). By hand:
    ///   f1 = (1,0) (0,1) (1,1) (2,1);  f2 = (1,1) (0,1) (1,2) (2,3)
    ///   q1 = 1, 1, 2, 3;               q2 = 3, 1, 4, 7
    ///   cosine = 1/sqrt2, 1, 3/sqrt10, 7/sqrt65 = 0.707107, 1, 0.948683, 0.868243
    /// The hand-set critics' outputs on the hand batch (`vs` holds their weights).
    fn hand_outputs(vs: &VarStore) -> (CriticOutput, CriticOutput) {
        let (q1, q2) = hand_set_critics(vs);
        let s = column(&[1.0, 0.0, 1.0, 2.0]);
        let a = column(&[0.0, 1.0, 1.0, 1.0]);
        let rng = d2q_framework::CriticRng::new(0);
        let pass = d2q_framework::PassContext::new(PassKind::Training, &rng);
        (q1.forward(&s, &a, pass), q2.forward(&s, &a, pass))
    }

    #[test]
    fn hand_set_critics_give_the_hand_computed_values() {
        let vs = VarStore::new(Device::Cpu);
        let (out1, out2) = hand_outputs(&vs);
        close_all(&out1.q, &[1.0, 1.0, 2.0, 3.0]);
        close_all(&out2.q, &[3.0, 1.0, 4.0, 7.0]);
        close_all(&out2.features, &[1.0, 1.0, 0.0, 1.0, 1.0, 2.0, 2.0, 3.0]);
    }

    #[test]
    fn correlation_and_beta_by_hand() {
        let vs = VarStore::new(Device::Cpu);
        let (out1, out2) = hand_outputs(&vs);
        // mean cosine = (0.707107 + 1 + 0.948683 + 0.868243) / 4 = 0.881008
        let corr = correlation(CorrFeatures::LastHidden, &out1, &out2);
        close(corr.double_value(&[]), 0.881_008);
        // Pearson of q1 = (1,1,2,3), q2 = (3,1,4,7): means 1.75, 3.75; cov = 6.75/4 = 1.6875;
        // var1 = 2.75/4 = 0.6875; var2 = 18.75/4 = 4.6875; r = 1.6875 / sqrt(0.6875 * 4.6875) = 0.940019
        close(correlation(CorrFeatures::QValues, &out1, &out2).double_value(&[]), 0.940_019);

        let beta = |b: Beta| beta_coefficient(&b, &corr, &out1.q, &out2.q);
        close(beta(Beta::Corr).double_value(&[]), 0.881_008);
        close(beta(Beta::Cov).double_value(&[]), 1.6875 / 0.6875); // 2.454545
        close(beta(Beta::Zero).double_value(&[]), 0.0);
        close(beta(Beta::Fixed(0.25)).double_value(&[]), 0.25);
        assert!(corr.requires_grad(), "corr carries gradient to the critics");
        for b in [Beta::Corr, Beta::Cov] {
            assert!(!beta(b).requires_grad(), "beta carries no gradient");
        }
    }

    #[test]
    fn loss_terms_by_hand() {
        let vs = VarStore::new(Device::Cpu);
        let (out1, out2) = hand_outputs(&vs);
        let corr = correlation(CorrFeatures::LastHidden, &out1, &out2);
        let y = column(&[2.0, 0.0, 2.0, 4.0]);
        let loss = CriticLoss::new(&out1.q, &out2.q, &y, &corr, 2.0);
        // MSE(q1, y) = (1 + 1 + 0 + 1) / 4 = 0.75;  MSE(q2, y) = (1 + 1 + 4 + 9) / 4 = 3.75
        // lambda corr^2 = 2 * 0.881008^2 = 1.552351
        close(loss.q1.double_value(&[]), 0.75);
        close(loss.q2.double_value(&[]), 3.75);
        close(loss.decorrelation.double_value(&[]), 1.552_351);
        close(loss.total().double_value(&[]), 0.75 + 3.75 + 1.552_351);
    }

    #[test]
    fn decorrelation_gradient_reaches_both_critics_hidden_layers() {
        let vs = VarStore::new(Device::Cpu);
        let (out1, out2) = hand_outputs(&vs);
        let corr = correlation(CorrFeatures::LastHidden, &out1, &out2);
        let loss = CriticLoss::new(&out1.q, &out2.q, &column(&[0.0; 4]), &corr, 2.0);
        loss.decorrelation.backward();
        let vars = vs.variables();
        for name in ["q1.hidden.0.weight", "q2.hidden.0.weight"] {
            let grad = vars[name].grad();
            assert!(grad.defined() && grad.abs().sum(Kind::Float).double_value(&[]) > 1e-3, "{name} gets gradient from the penalty");
        }
        let out_grad = vars["q1.out.weight"].grad();
        assert!(!out_grad.defined() || out_grad.abs().sum(Kind::Float).double_value(&[]) == 0.0, "the penalty does not touch the output layer");
    }

    /// The written-out gradient of Eq. (qdloss) equals autograd's, for both `corr` kinds, on
    /// spread-out outputs with some features zero (ReLU) and one sample's features all zero.
    #[test]
    fn critic_loss_gradient_matches_autograd() {
        // Spread-out values without torch's generator (other tests draw from it meanwhile).
        let spread = |n: usize, salt: usize| -> Vec<f32> { (0..n).map(|i| ((i * 37 + salt * 11) % 23) as f32 * 0.25 - 2.5).collect() };
        let q = Tensor::from_slice(&spread(12, 1)).view([2, 6, 1]);
        let features = Tensor::from_slice(&spread(60, 2)).view([2, 6, 5]).relu();
        let _ = features.get(1).get(2).zero_();
        let y = Tensor::from_slice(&spread(6, 3)).view([6, 1]);
        for kind in [CorrFeatures::LastHidden, CorrFeatures::QValues] {
            let out = CriticOutput { q: q.copy().set_requires_grad(true), features: features.copy().set_requires_grad(true) };
            let corr = correlation(kind, &out.member(0), &out.member(1));
            let loss = CriticLoss::new(&out.q.get(0), &out.q.get(1), &y, &corr, 2.0).total();
            let want = Tensor::run_backward(&[&loss], &[&out.q, &out.features], false, false);

            // Both implementations of the cosine's gradient are checked against autograd in
            // `d2q_framework::nn::cosine`; `correlation_with_gradient` takes the CPU one here.
            let (corr_by_hand, grad_q_corr, grad_features_corr) = correlation_with_gradient(kind, &out);
            close(corr_by_hand.double_value(&[]), corr.double_value(&[]));
            let (grad_q, grad_features) = critic_loss_gradient(&out, &y, &corr_by_hand, (grad_q_corr, grad_features_corr), 2.0);
            assert!(grad_q.allclose(&want[0], 1e-5, 1e-6, false), "{kind:?}: dL/dq {grad_q} vs {}", want[0]);
            match grad_features {
                Some(grad) => assert!(grad.allclose(&want[1], 1e-5, 1e-6, false), "{kind:?}: dL/dfeatures {grad} vs {}", want[1]),
                None => assert!(!want[1].defined() || want[1].abs().max().double_value(&[]) == 0.0, "{kind:?}: the loss reads no features"),
            }
        }
    }

    #[test]
    fn decorrelated_q_and_targets_by_hand() {
        // Q = q1 - beta (q2 - E): beta 0.5, q1 = (1,1,2,3), q2 = (3,1,4,7), E = (2,1,5,6)
        //   = (1 - 0.5, 1 - 0, 2 + 0.5, 3 - 0.5) = (0.5, 1, 2.5, 2.5)
        let q = decorrelated_q(&column(&[1.0, 1.0, 2.0, 3.0]), &column(&[3.0, 1.0, 4.0, 7.0]), &column(&[2.0, 1.0, 5.0, 6.0]), &Tensor::from(0.5f32));
        close_all(&q, &[0.5, 1.0, 2.5, 2.5]);

        // r = (1, 0, -1, 2), d = (0, 1, 0, 0), gamma = 0.5, Q' = (4, 2, -2, 3), q2' = (3, 5, -1, 6), q1' = (5, 1, 0, 2)
        let next = NextValues { q1: column(&[5.0, 1.0, 0.0, 2.0]), q2: column(&[3.0, 5.0, -1.0, 6.0]), q: column(&[4.0, 2.0, -2.0, 3.0]) };
        let (r, d) = (column(&[1.0, 0.0, -1.0, 2.0]), column(&[0.0, 1.0, 0.0, 0.0]));
        // min(Q', q2') = (3, 2, -2, 3): y = (1 + 1.5, 0 (terminal), -1 - 1, 2 + 1.5)
        close_all(&d2q_target(&r, &d, &next, TargetMin::QAndQ2, 0.5), &[2.5, 0.0, -2.0, 3.5]);
        // min(q1', q2') = (3, 1, -1, 2): y = (2.5, 0, -1.5, 3)
        close_all(&d2q_target(&r, &d, &next, TargetMin::Q1AndQ2, 0.5), &[2.5, 0.0, -1.5, 3.0]);
    }

    /// A D2Q agent of 8-8 networks and batch 4, with `keys` of `[agent]` on top.
    fn tiny(keys: &str) -> D2q {
        tch::manual_seed(0);
        let config = config(&format!("hidden = [8, 8]\nbatch_size = 4\nbuffer_size = 10\n{keys}"));
        D2q::new(&AgentContext { obs_dim: 3, act_dim: 2, seed: 0, device: tch::Device::Cpu }, config).unwrap()
    }

    #[test]
    fn one_update_logs_the_loss_of_eq_qdloss() {
        let mut agent = tiny("policy_delay = 1000");
        let batch = tiny_batch(3, 2);
        // Each member on its own (not the fused pass the update takes).
        let (critics, pass) = (&agent.critics.online, agent.critics.pass(PassKind::Training));
        let (out1, out2) = (critics.forward_member(0, &batch.obs, &batch.action, pass), critics.forward_member(1, &batch.obs, &batch.action, pass));
        let corr = correlation(CorrFeatures::LastHidden, &out1, &out2).detach();
        let noise = Tensor::from_slice(&gaussian(&mut Pcg64::seed_from_u64(NOISE_SEED), 8, 0.2)).view([4, 2]);
        let next_action = smoothed_target_action(&agent.actor.target.forward(&batch.next_obs), &noise, 0.5);
        let q1n = agent.critics.target.forward_member(0, &batch.next_obs, &next_action, pass).q.detach();
        let q2n = agent.critics.target.forward_member(1, &batch.next_obs, &next_action, pass).q.detach();
        // expectation "target": Q' = q1' - beta (q2' - q2') = q1'
        let y = d2q_target(&batch.reward, &batch.terminated, &NextValues { q: q1n.shallow_clone(), q1: q1n, q2: q2n }, TargetMin::QAndQ2, 0.99);
        let want = CriticLoss::new(&out1.q.detach(), &out2.q.detach(), &y, &corr, 2.0);

        let metrics = agent.update(&batch);
        let get = |name: &str| metrics.iter().find(|(n, _)| *n == name).unwrap().1;
        close(get("q1_loss"), want.q1.double_value(&[]));
        close(get("q2_loss"), want.q2.double_value(&[]));
        close(get("decorrelation_loss"), want.decorrelation.double_value(&[]));
        close(get("critic_loss"), want.total().double_value(&[]));
        close(get("corr"), corr.double_value(&[]));
        close(get("beta"), corr.double_value(&[]));
        close(get("target_mean"), y.mean(Kind::Float).double_value(&[]));
    }

    #[test]
    fn reduced_d2q_is_td3() {
        let reduced = config("hidden = [16, 16]\nlambda = 0.0\nbeta = \"zero\"\ntarget_min = \"q1-q2\"\nactor_objective = \"q1\"\npolicy_delay = 2");
        let ctx = AgentContext { obs_dim: 3, act_dim: 2, seed: 5, device: tch::Device::Cpu };
        let mut d2q = D2q::new(&ctx, reduced).unwrap();
        let mut td3 = Td3::new(&ctx, config::<Td3Config>("hidden = [16, 16]")).unwrap();
        // The same initial weights (through files: tests share torch's global generator, so
        // seeding it twice would race with other tests).
        let dir = tempfile::tempdir().unwrap();
        d2q.save(dir.path()).unwrap();
        td3.load(dir.path()).unwrap();
        let batches: Vec<Batch> = (0..7).map(|_| tiny_batch(3, 2)).collect();
        let start = snapshot(&td3.critics().vs);
        for batch in &batches {
            d2q.update(batch);
            td3.update(batch);
        }
        assert!(changed(&start, &td3.critics().vs), "the networks did learn");
        let pairs = [
            (&d2q.actor.vs, &td3.actor().vs),
            (&d2q.actor.target_vs, &td3.actor().target_vs),
            (&d2q.critics.vs, &td3.critics().vs),
            (&d2q.critics.target_vs, &td3.critics().target_vs),
        ];
        for (a, b) in pairs {
            let b = b.variables();
            for (name, t) in a.variables() {
                assert!(t.allclose(&b[&name], 1e-5, 1e-7, false), "{name} differs between reduced D2Q and TD3");
            }
        }
        assert_eq!(d2q.act(&[0.1, 0.2, 0.3], ActMode::Explore), td3.act(&[0.1, 0.2, 0.3], ActMode::Explore), "same noise stream");
    }

    /// `expectation = "running-mean"`: the first batch's mean of `q2(s, a)`, then
    /// `(1 - rate) m + rate mean`, each with the critics as the update finds them. The other
    /// estimators keep no running mean.
    #[test]
    fn running_mean_of_q2_by_hand() {
        let mut agent = tiny("expectation = \"running-mean\"\nrunning_mean_rate = 0.25");
        let q2_mean = |agent: &D2q, batch: &Batch| {
            agent.critics.online.forward(&batch.obs, &batch.action, agent.critics.pass(PassKind::Evaluation)).q.get(1).mean(Kind::Float).double_value(&[])
        };
        let (first, second) = (tiny_batch(3, 2), tiny_batch(3, 2));
        let m1 = q2_mean(&agent, &first);
        agent.update(&first);
        assert!((agent.rule.running_q2.unwrap() - m1).abs() < 1e-6, "{:?} vs {m1}", agent.rule.running_q2);
        let m2 = q2_mean(&agent, &second);
        assert!((m2 - m1).abs() > 1e-3, "the two batch means differ: {m1} {m2}");
        agent.update(&second);
        let want = 0.75 * m1 + 0.25 * m2;
        assert!((agent.rule.running_q2.unwrap() - want).abs() < 1e-6, "{:?} vs {want}", agent.rule.running_q2);

        let mut target = tiny("");
        target.update(&first);
        assert_eq!(target.rule.running_q2, None, "expectation = \"target\" keeps no running mean");
    }

    #[test]
    fn every_knob_runs_an_update_with_finite_metrics() {
        for expectation in ["target", "batch-mean", "running-mean"] {
            for corr_features in ["last-hidden", "q-values"] {
                for beta in ["\"corr\"", "\"cov\"", "0.5"] {
                    let keys = format!("expectation = \"{expectation}\"\ncorr_features = \"{corr_features}\"\nbeta = {beta}\npolicy_delay = 1");
                    let mut agent = tiny(&keys);
                    let metrics = agent.update(&tiny_batch(3, 2));
                    assert!(metrics.iter().all(|(_, v)| v.is_finite()), "{keys}: {metrics:?}");
                    assert!(metrics.iter().any(|(n, _)| *n == "actor_loss"));
                }
            }
        }
    }

    #[test]
    fn config_accepts_every_beta_form_and_names_bad_values() {
        let parse = |text: &str| -> Result<D2qConfig, ConfigError> {
            let config: D2qConfig = parse_section(&toml::from_str(text).unwrap())?;
            config.validate().map(|()| config)
        };
        assert_eq!(parse("beta = \"corr\"").unwrap().beta, Beta::Corr);
        assert_eq!(parse("beta = \"cov\"").unwrap().beta, Beta::Cov);
        assert_eq!(parse("beta = \"zero\"").unwrap().beta, Beta::Zero);
        assert_eq!(parse("beta = 0.5").unwrap().beta, Beta::Fixed(0.5));
        assert_eq!(parse("beta = 0").unwrap().beta, Beta::Fixed(0.0));
        let err = parse("beta = \"corelation\"").unwrap_err();
        assert_eq!(err.path, "beta");
        assert!(err.message.contains("unknown beta `corelation`"), "{}", err.message);
        assert_eq!(parse("beta = 1.5").unwrap_err().path, "beta");
        assert_eq!(parse("lambda = -1.0").unwrap_err().path, "lambda");
        let err = parse("expectation = \"mean\"").unwrap_err();
        assert_eq!(err.path, "expectation");
        assert!(err.message.contains("batch-mean"), "{}", err.message);
        let parsed = parse("target_min = \"q1-q2\"\nactor_objective = \"q1\"\ncorr_features = \"q-values\"").unwrap();
        assert_eq!((parsed.target_min, parsed.actor_objective, parsed.corr_features), (TargetMin::Q1AndQ2, ActorObjective::Q1, CorrFeatures::QValues));
        // The resolved table round-trips.
        let table = to_table(&D2qConfig { beta: Beta::Fixed(0.25), ..D2qConfig::default() });
        assert_eq!(parse_section::<D2qConfig>(&table).unwrap().beta, Beta::Fixed(0.25));
    }
}
