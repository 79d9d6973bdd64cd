//! Estimation bias: how far an agent's value estimates are from the returns its policy actually
//! collects, measured at every evaluation (the question of TD3's Figure 1, Fujimoto et al. 2018,
//! Section 4.1, and of the D2Q paper's Sections 1 and 3).
//!
//! For every state `s_t` an evaluation episode visits and the action `a_t` the deterministic
//! policy took there, the agent's estimate `Q(s_t, a_t)` ([`Agent::value_estimates`]) is compared
//! with the discounted return collected from there, `G_t = sum_k gamma^k r_{t+k}`. On a MuJoCo
//! task both the env and the evaluated policy are deterministic, so one rollout gives
//! `Q^pi(s_t, a_t)` itself, not a sample of it (TD3's protocol averages many rollouts from
//! replay-buffer states because its policies and envs were not).
//!
//! **Truncation.** An episode cut by its time limit lacks the tail of `G_t` near its end. Its
//! states count only while at least [`tail_steps`]`(gamma)` steps are left (459 at gamma 0.99),
//! so the missing tail, `gamma^k G_{t+k}`, weighs at most [`TAIL_WEIGHT`] (1%) of a return
//! of the same size; the later states are left out. An episode that terminated (Hopper fell) has
//! its exact `G_t` at every state, and all of them count.
//!
//! **What an evaluation records** ([`EstimationBias`]): the states counted, the mean error
//! `mean(Q - G)` (positive: overestimation), its standard deviation over the states, the mean
//! error over `mean |G|`, and for twin critics each critic's mean error and the Pearson
//! correlation of the two critics' errors `(q1 - G, q2 - G)`: the quantity decorrelating the
//! critics is meant to lower.

use serde::{Deserialize, Serialize};

use crate::api::agent::{Agent, ValueEstimates};
use crate::run::policy_evaluation::Episode;

/// The largest weight the missing tail of a counted state's return may have: `gamma^k` for the
/// `k` steps left before a time-limit truncation.
pub const TAIL_WEIGHT: f64 = 0.01;

/// The steps a state must have left before a truncation for its return to count: the smallest
/// `k` with `gamma^k <= TAIL_WEIGHT` (459 at gamma 0.99; 0 at gamma 0, where `G_t = r_t`).
pub fn tail_steps(gamma: f64) -> usize {
    if gamma <= 0.0 {
        return 0;
    }
    if gamma >= 1.0 {
        return usize::MAX;
    }
    (TAIL_WEIGHT.ln() / gamma.ln()).ceil() as usize
}

/// `G_t = r_t + gamma G_{t+1}` for every step of an episode, the last step's return its reward.
pub fn discounted_returns(rewards: &[f64], gamma: f64) -> Vec<f64> {
    let mut returns = vec![0.0; rewards.len()];
    let mut next = 0.0;
    for (t, reward) in rewards.iter().enumerate().rev() {
        next = reward + gamma * next;
        returns[t] = next;
    }
    returns
}

/// How many of an episode's first states have a return that counts: all of them when it
/// `terminated`, else those with at least [`tail_steps`] steps left.
pub fn counted_states(length: usize, terminated: bool, gamma: f64) -> usize {
    if terminated {
        length
    } else {
        length.saturating_sub(tail_steps(gamma))
    }
}

/// The twin critics' part of an [`EstimationBias`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TwinBias {
    /// `mean(q1 - G)`.
    pub q1: Option<f64>,
    /// `mean(q2 - G)`.
    pub q2: Option<f64>,
    /// Pearson correlation of `q1 - G` and `q2 - G` over the states; `None` when either error
    /// is constant.
    pub error_corr: Option<f64>,
}

/// One evaluation's estimation bias. The values are `None` when no state counted (every episode
/// was truncated before [`tail_steps`] steps).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EstimationBias {
    /// States whose return counted.
    pub states: u64,
    /// `mean(Q - G)`: positive when the agent overestimates.
    pub mean: Option<f64>,
    /// Population standard deviation of `Q - G` over the states.
    pub std: Option<f64>,
    /// `mean(Q - G) / mean |G|`; `None` when every return is 0.
    pub normalized: Option<f64>,
    /// For an agent with twin critics.
    pub twins: Option<TwinBias>,
}

impl EstimationBias {
    /// The bias of `estimates` of the states whose discounted `returns` are given (the same
    /// states in the same order).
    pub fn of(estimates: &ValueEstimates, returns: &[f64]) -> Self {
        let errors = |values: &[f64]| -> Vec<f64> { values.iter().zip(returns).map(|(q, g)| q - g).collect() };
        let error = errors(&estimates.estimate);
        let mean_abs_return = mean(&returns.iter().map(|g| g.abs()).collect::<Vec<_>>());
        let twins = estimates.twins.as_ref().map(|[q1, q2]| {
            let (e1, e2) = (errors(q1), errors(q2));
            TwinBias { q1: mean(&e1), q2: mean(&e2), error_corr: pearson(&e1, &e2) }
        });
        Self {
            states: returns.len() as u64,
            mean: mean(&error),
            std: std(&error),
            normalized: mean(&error).zip(mean_abs_return).filter(|&(_, scale)| scale > 0.0).map(|(bias, scale)| bias / scale),
            twins,
        }
    }

    /// Measures `agent`'s bias on the evaluation `episodes`; `None` for an agent without value
    /// estimates. One pass of its critics over every visited state.
    pub fn measure(agent: &mut dyn Agent, episodes: &[Episode]) -> Option<Self> {
        StateValues::of(agent, episodes).map(|states| states.bias())
    }

    /// The named values an evaluation row gets (`eval.csv` columns and `metrics.jsonl` keys),
    /// in order: `bias_states`, `bias_mean`, `bias_std`, `bias_normalized`, and for twin critics
    /// `q1_bias`, `q2_bias`, `error_corr`.
    pub fn columns(&self) -> Vec<(&'static str, Option<f64>)> {
        let mut columns =
            vec![("bias_states", Some(self.states as f64)), ("bias_mean", self.mean), ("bias_std", self.std), ("bias_normalized", self.normalized)];
        if let Some(twins) = &self.twins {
            columns.extend([("q1_bias", twins.q1), ("q2_bias", twins.q2), ("error_corr", twins.error_corr)]);
        }
        columns
    }
}

/// Every state the evaluation episodes visited, in order: the agent's value estimates there,
/// the discounted return collected from there, and whether that return counts (see the module
/// doc's truncation rule). `d2q eval --steps-out` writes it row by row.
#[derive(Clone, Debug, PartialEq)]
pub struct StateValues {
    /// The agent's estimates of every visited `(s_t, a_t)`.
    pub estimates: ValueEstimates,
    /// `G_t` of every visited state.
    pub returns: Vec<f64>,
    /// Whether `G_t` counts: the episode terminated, or at least [`tail_steps`] steps were left.
    pub counted: Vec<bool>,
}

impl StateValues {
    /// One pass of `agent`'s critics over every state of `episodes`; `None` for an agent without
    /// value estimates.
    pub fn of(agent: &mut dyn Agent, episodes: &[Episode]) -> Option<Self> {
        let obs: Vec<f32> = episodes.iter().flat_map(|e| e.trajectory.obs.iter().copied()).collect();
        let actions: Vec<f32> = episodes.iter().flat_map(|e| e.trajectory.actions.iter().copied()).collect();
        let estimates = agent.value_estimates(&obs, &actions)?;
        let (mut returns, mut counted) = (Vec::new(), Vec::new());
        for episode in episodes {
            let rewards = &episode.trajectory.rewards;
            let keep = counted_states(rewards.len(), episode.trajectory.terminated, estimates.gamma);
            returns.extend(discounted_returns(rewards, estimates.gamma));
            counted.extend((0..rewards.len()).map(|t| t < keep));
        }
        Some(Self { estimates, returns, counted })
    }

    /// The bias over the states that count.
    pub fn bias(&self) -> EstimationBias {
        let keep = |values: &[f64]| -> Vec<f64> { values.iter().zip(&self.counted).filter(|(_, &c)| c).map(|(&v, _)| v).collect() };
        let counted = ValueEstimates {
            gamma: self.estimates.gamma,
            estimate: keep(&self.estimates.estimate),
            twins: self.estimates.twins.as_ref().map(|[q1, q2]| [keep(q1), keep(q2)]),
        };
        EstimationBias::of(&counted, &keep(&self.returns))
    }
}

fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

fn std(values: &[f64]) -> Option<f64> {
    let m = mean(values)?;
    Some((values.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / values.len() as f64).sqrt())
}

/// The Pearson correlation of `x` and `y`; `None` with fewer than two points or a constant one.
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    let (mx, my) = (mean(x)?, mean(y)?);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    (x.len() >= 2 && sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::policy_evaluation::Trajectory;

    fn close(got: Option<f64>, want: f64) {
        let got = got.expect("a value");
        assert!((got - want).abs() < 1e-9, "got {got}, want {want}");
    }

    #[test]
    fn returns_are_discounted_from_the_end() {
        // G_2 = 4, G_1 = 2 + 0.5 * 4 = 4, G_0 = 1 + 0.5 * 4 = 3.
        assert_eq!(discounted_returns(&[1.0, 2.0, 4.0], 0.5), [3.0, 4.0, 4.0]);
        assert_eq!(discounted_returns(&[], 0.99), Vec::<f64>::new());
    }

    #[test]
    fn truncated_episodes_count_only_states_whose_missing_tail_is_small() {
        assert_eq!(tail_steps(0.99), 459, "0.99^459 = 0.00994 <= 0.01 < 0.99^458");
        assert!(0.99_f64.powi(459) <= TAIL_WEIGHT && 0.99_f64.powi(458) > TAIL_WEIGHT);
        assert_eq!(tail_steps(0.5), 7, "0.5^7 = 0.0078");
        assert_eq!(counted_states(1000, false, 0.99), 541);
        assert_eq!(counted_states(300, false, 0.99), 0, "Pendulum's 200-step and other short time limits count nothing");
        assert_eq!(counted_states(300, true, 0.99), 300, "a terminated episode's returns are exact");
        assert_eq!(counted_states(5, false, 0.0), 5, "gamma 0: G_t = r_t is never truncated");
    }

    fn estimates(estimate: &[f64], twins: Option<[&[f64]; 2]>) -> ValueEstimates {
        ValueEstimates { gamma: 0.5, estimate: estimate.to_vec(), twins: twins.map(|[a, b]| [a.to_vec(), b.to_vec()]) }
    }

    #[test]
    fn the_bias_is_zero_where_q_equals_g_and_the_offset_where_it_does_not() {
        let returns = [3.0, 4.0, -4.0];
        let exact = EstimationBias::of(&estimates(&returns, None), &returns);
        assert_eq!((exact.states, exact.mean, exact.std, exact.normalized, exact.twins), (3, Some(0.0), Some(0.0), Some(0.0), None));

        // Errors 1, 1, 4: mean 2, population std sqrt(2), mean |G| = 11/3.
        let off = EstimationBias::of(&estimates(&[4.0, 5.0, 0.0], None), &returns);
        close(off.mean, 2.0);
        close(off.std, 2.0_f64.sqrt());
        close(off.normalized, 2.0 / (11.0 / 3.0));
    }

    #[test]
    fn the_twin_critics_errors_correlate_as_constructed() {
        let returns = [0.0, 0.0, 0.0, 0.0];
        // q2's errors are q1's mirrored: correlation -1; the same errors: +1.
        let mirrored = EstimationBias::of(&estimates(&[1.0, 2.0, 3.0, 4.0], Some([&[1.0, 2.0, 3.0, 4.0], &[4.0, 3.0, 2.0, 1.0]])), &returns);
        let twins = mirrored.twins.unwrap();
        close(twins.error_corr, -1.0);
        close(twins.q1, 2.5);
        close(twins.q2, 2.5);
        assert_eq!(mirrored.normalized, None, "every return is 0");
        let same = EstimationBias::of(&estimates(&[0.0; 4], Some([&[1.0, 2.0, 3.0, 4.0], &[2.0, 4.0, 6.0, 8.0]])), &returns);
        close(same.twins.unwrap().error_corr, 1.0);
        // e1 = (1, -1, 1, -1), e2 = (1, 1, -1, -1): uncorrelated.
        let orthogonal = EstimationBias::of(&estimates(&[0.0; 4], Some([&[1.0, -1.0, 1.0, -1.0], &[1.0, 1.0, -1.0, -1.0]])), &returns);
        close(orthogonal.twins.unwrap().error_corr, 0.0);
        let constant = EstimationBias::of(&estimates(&[0.0; 4], Some([&[1.0; 4], &[1.0, 2.0, 3.0, 4.0]])), &returns);
        assert_eq!(constant.twins.unwrap().error_corr, None);
    }

    /// An agent whose value of a state is the state's first number plus `offset`, and `2x` and
    /// `offset` for its twins.
    struct SetValues {
        offset: f64,
        seen: usize,
    }

    impl Agent for SetValues {
        fn act(&mut self, _: &[f32], _: crate::api::agent::ActMode) -> Vec<f32> {
            vec![0.0]
        }
        fn update(&mut self, _: &crate::api::replay_buffer::Batch) -> crate::api::agent::Metrics {
            Vec::new()
        }
        fn replay_settings(&self) -> crate::api::agent::ReplaySettings {
            unreachable!()
        }
        fn save(&self, _: &std::path::Path) -> anyhow::Result<()> {
            Ok(())
        }
        fn load(&mut self, _: &std::path::Path) -> anyhow::Result<()> {
            Ok(())
        }
        fn checkpoint(&self, _: &mut crate::api::checkpoint::State) -> anyhow::Result<()> {
            Ok(())
        }
        fn restore(&mut self, _: &crate::api::checkpoint::State) -> anyhow::Result<()> {
            Ok(())
        }
        fn value_estimates(&mut self, obs: &[f32], actions: &[f32]) -> Option<ValueEstimates> {
            assert_eq!(obs.len(), actions.len(), "one-number states and actions");
            self.seen = obs.len();
            let estimate: Vec<f64> = obs.iter().map(|&o| f64::from(o) + self.offset).collect();
            Some(ValueEstimates { gamma: 0.5, twins: Some([estimate.iter().map(|v| 2.0 * v).collect(), vec![self.offset; obs.len()]]), estimate })
        }
    }

    /// An episode of one-number states whose values are their returns at gamma 0.5.
    fn episode(rewards: &[f64], terminated: bool) -> Episode {
        let returns = discounted_returns(rewards, 0.5);
        Episode {
            ret: rewards.iter().sum(),
            length: rewards.len() as u64,
            info: Vec::new(),
            trajectory: Trajectory {
                obs: returns.iter().map(|&g| g as f32).collect(),
                actions: vec![0.0; rewards.len()],
                rewards: rewards.to_vec(),
                terminated,
            },
        }
    }

    #[test]
    fn measuring_counts_the_terminated_episode_whole_and_the_truncated_one_up_to_its_tail() {
        // tail_steps(0.5) = 7: a truncated 10-step episode counts its first 3 states.
        let episodes = [episode(&[1.0, 2.0, 4.0], true), episode(&[1.0; 10], false)];
        let mut exact = SetValues { offset: 0.0, seen: 0 };
        let bias = EstimationBias::measure(&mut exact, &episodes).unwrap();
        assert_eq!(exact.seen, 13, "one pass over every visited state");
        assert_eq!(bias.states, 6);
        close(bias.mean, 0.0);
        let mut over = SetValues { offset: 1.5, seen: 0 };
        let bias = EstimationBias::measure(&mut over, &episodes).unwrap();
        close(bias.mean, 1.5);
        close(bias.std, 0.0);
        let twins = bias.twins.unwrap();
        let truncated: f64 = (7..=9).map(|k| 2.0 - 0.5_f64.powi(k)).sum();
        close(twins.q2, 1.5 - (3.0 + 4.0 + 4.0 + truncated) / 6.0);
        assert!(twins.q1.unwrap() > 1.5, "q1 = 2 (G + 1.5) overestimates more");
    }

    #[test]
    fn columns_name_each_value_and_add_the_twins_only_for_twin_critics() {
        let one = EstimationBias::of(&estimates(&[1.0], None), &[1.0]);
        assert_eq!(one.columns().iter().map(|(n, _)| *n).collect::<Vec<_>>(), ["bias_states", "bias_mean", "bias_std", "bias_normalized"]);
        let two = EstimationBias::of(&estimates(&[1.0], Some([&[1.0], &[1.0]])), &[1.0]);
        assert_eq!(two.columns().len(), 7);
        let none = EstimationBias::of(&estimates(&[], Some([&[], &[]])), &[]);
        assert_eq!(
            none.columns()[1..],
            [("bias_mean", None), ("bias_std", None), ("bias_normalized", None), ("q1_bias", None), ("q2_bias", None), ("error_corr", None)]
        );
    }
}
