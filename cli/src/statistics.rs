//! The numbers of a results table: the paper's smoothed-maximum metric, mean ± std over seeds,
//! and the interquartile mean with a stratified-bootstrap confidence interval as `rliable`
//! (Agarwal et al. 2021, "Deep RL at the Edge of the Statistical Precipice") computes them.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Trailing moving average over the last up to `window` values: `s[i] = mean(x[max(0, i-w+1)..=i])`.
///
/// The paper reports returns "averaged with window size 10"; a trailing window never uses an
/// evaluation from the future, and the first `window - 1` points average what exists so far
/// (so a plotted curve starts at step 0).
pub fn trailing_average(values: &[f64], window: usize) -> Vec<f64> {
    let window = window.max(1);
    let mut sum = 0.0;
    values
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            sum += v;
            if i >= window {
                sum -= values[i - window];
            }
            sum / (i + 1).min(window) as f64
        })
        .collect()
}

/// The paper's metric for one run, "max average return": the highest mean of `window`
/// consecutive evaluations, that is the maximum of [`trailing_average`] over the points whose
/// window is full (`i >= window - 1`). The partial windows at the start are left out: a max over
/// them would favour a lucky single early evaluation. A curve shorter than `window` gives the
/// mean of all its evaluations.
pub fn max_average_return(returns: &[f64], window: usize) -> f64 {
    let window = window.max(1).min(returns.len().max(1));
    trailing_average(returns, window).into_iter().skip(window - 1).fold(f64::NEG_INFINITY, f64::max)
}

/// Mean of `values` (NaN when empty).
pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// Population standard deviation (numpy's default `np.std`, ddof = 0), as over-seed spreads in
/// TD3-style tables are usually computed; 0 for a single value.
pub fn std(values: &[f64]) -> f64 {
    let m = mean(values);
    (values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / values.len() as f64).sqrt()
}

/// Interquartile mean: `scipy.stats.trim_mean(values, 0.25)`, which `rliable`'s `aggregate_iqm`
/// calls. It drops `floor(0.25 n)` values from each end of the sorted values and averages the
/// rest (no fractional weighting), so for 5 seeds it is the mean of the middle 3.
pub fn interquartile_mean(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let cut = sorted.len() / 4;
    mean(&sorted[cut..sorted.len() - cut])
}

/// The `q`-th percentile (0 to 100) of `values`, interpolating linearly between the two closest
/// ranks as `numpy.percentile` does by default.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let rank = q / 100.0 * (sorted.len() - 1) as f64;
    let (low, high) = (rank.floor() as usize, rank.ceil() as usize);
    sorted[low] + (sorted[high] - sorted[low]) * (rank - low as f64)
}

/// A point estimate with a confidence interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    /// The statistic on the data itself.
    pub estimate: f64,
    /// Lower end of the interval.
    pub low: f64,
    /// Upper end of the interval.
    pub high: f64,
}

impl Interval {
    /// Whether there is an interval: `false` from [`bootstrap_interval`] when every stratum
    /// holds one run (`low` and `high` NaN).
    pub fn is_defined(&self) -> bool {
        !self.low.is_nan() && !self.high.is_nan()
    }

    /// `[low, high]` with `number` formatting both ends, or, without an interval, why not (`runs`
    /// runs, one per stratum).
    pub fn bracket(&self, runs: usize, number: impl Fn(f64) -> String) -> String {
        match (self.is_defined(), runs) {
            (true, _) => format!("[{}, {}]", number(self.low), number(self.high)),
            (false, 1) => "[no interval: one run]".to_owned(),
            (false, _) => "[no interval: one run per stratum]".to_owned(),
        }
    }
}

/// [`stratified_bootstrap`], or no interval (`low` and `high` NaN) where no task holds two runs:
/// every resample would be the data itself, and an interval of zero width would read as
/// certainty where there is one run of each.
pub fn bootstrap_interval(tasks: &[Vec<f64>], statistic: fn(&[f64]) -> f64, reps: usize, confidence: f64, seed: u64) -> Interval {
    if tasks.iter().all(|t| t.len() < 2) {
        let pooled: Vec<f64> = tasks.concat();
        return Interval { estimate: statistic(&pooled), low: f64::NAN, high: f64::NAN };
    }
    stratified_bootstrap(tasks, statistic, reps, confidence, seed)
}

/// Stratified bootstrap, `rliable`'s `StratifiedBootstrap` with the percentile interval: each of
/// `reps` resamples draws, for every task (stratum) separately, as many runs as the task has,
/// uniformly with replacement; `statistic` is applied to all drawn scores together, and the
/// interval is the `(1 - confidence) / 2` and `(1 + confidence) / 2` percentiles of the
/// resampled statistics. Seeded, so a report is reproducible.
///
/// # Panics
/// If a task has no scores or `reps` is 0 (the callers check both).
pub fn stratified_bootstrap(tasks: &[Vec<f64>], statistic: fn(&[f64]) -> f64, reps: usize, confidence: f64, seed: u64) -> Interval {
    assert!(reps > 0 && tasks.iter().all(|t| !t.is_empty()), "the bootstrap needs scores and at least one resample");
    let pooled: Vec<f64> = tasks.iter().flatten().copied().collect();
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut sample = Vec::with_capacity(pooled.len());
    let statistics: Vec<f64> = (0..reps)
        .map(|_| {
            sample.clear();
            for task in tasks {
                sample.extend((0..task.len()).map(|_| task[rng.random_range(0..task.len())]));
            }
            statistic(&sample)
        })
        .collect();
    let tail = (1.0 - confidence) / 2.0 * 100.0;
    Interval { estimate: statistic(&pooled), low: percentile(&statistics, tail), high: percentile(&statistics, 100.0 - tail) }
}

/// The scores of two groups in one stratum: the runs of a row and of the baseline that share
/// everything but the seed and the compared keys.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stratum {
    /// The row's scores.
    pub a: Vec<f64>,
    /// The baseline's scores.
    pub b: Vec<f64>,
}

/// A permutation test's observed difference, its p-value and how it was found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PermutationTest {
    /// The observed `mean(a) - mean(b)` over all strata's scores.
    pub difference: f64,
    /// The share of relabellings whose difference of means is at least as far from 0 as the
    /// observed one (two-sided).
    pub p_value: f64,
    /// True when every relabelling was enumerated; false for a Monte Carlo estimate.
    pub exact: bool,
}

/// Relabellings enumerated exactly up to this many; beyond, [`PERMUTATION_RESAMPLES`] random ones.
pub const EXACT_PERMUTATIONS: u64 = 1_000_000;

/// Random relabellings of a Monte Carlo permutation test.
pub const PERMUTATION_RESAMPLES: usize = 100_000;

/// Two-sided permutation test of `mean(a) - mean(b)` over all strata's scores together, with the
/// labels exchanged only within a stratum (the null hypothesis: in every stratum, which group a
/// run belongs to makes no difference). When there are at most [`EXACT_PERMUTATIONS`]
/// relabellings (the product over strata of the ways to split a stratum's scores into groups of
/// its sizes), every one is counted, as `benches/permutation_test.py` does for one stratum;
/// otherwise [`PERMUTATION_RESAMPLES`] seeded random relabellings give `(1 + hits) / (1 +
/// resamples)` (Phipson and Smyth 2010: never 0). Strata holding only one group change nothing
/// and are kept as they are.
///
/// # Panics
/// If either group is empty over all strata.
pub fn permutation_test(strata: &[Stratum], seed: u64) -> PermutationTest {
    let (na, nb) = (strata.iter().map(|s| s.a.len()).sum::<usize>(), strata.iter().map(|s| s.b.len()).sum::<usize>());
    assert!(na > 0 && nb > 0, "a permutation test needs scores in both groups");
    let total: f64 = strata.iter().flat_map(|s| s.a.iter().chain(&s.b)).sum();
    // mean(a) - mean(b) from the sum of the scores labelled a.
    let difference = |sum_a: f64| sum_a / na as f64 - (total - sum_a) / nb as f64;
    let signed = difference(strata.iter().flat_map(|s| &s.a).sum());
    let observed = signed.abs();
    // Sums in another order differ by rounding: a relabelling within this of the observed
    // difference ties with it.
    let scale = strata.iter().flat_map(|s| s.a.iter().chain(&s.b)).fold(1.0f64, |m, x| m.max(x.abs()));
    let at_least_observed = |sum_a: f64| difference(sum_a).abs() >= observed - 1e-9 * scale;
    let mixed: Vec<(Vec<f64>, usize)> =
        strata.iter().filter(|s| !s.a.is_empty() && !s.b.is_empty()).map(|s| (s.a.iter().chain(&s.b).copied().collect(), s.a.len())).collect();
    let fixed: f64 = strata.iter().filter(|s| s.b.is_empty()).flat_map(|s| &s.a).sum();
    let relabellings = mixed.iter().try_fold(1u64, |n, (pooled, k)| binomial(pooled.len(), *k).and_then(|c| n.checked_mul(c)));
    if relabellings.is_some_and(|n| n <= EXACT_PERMUTATIONS) {
        // Every stratum's subset sums, then every combination of one sum per stratum.
        let sums: Vec<Vec<f64>> = mixed
            .iter()
            .map(|(pooled, k)| {
                let mut sums = Vec::new();
                for_each_subset_sum(pooled, *k, &mut |sum| sums.push(sum));
                sums
            })
            .collect();
        let (mut splits, mut hits) = (0u64, 0u64);
        for_each_combination_sum(&sums, fixed, &mut |sum_a| {
            splits += 1;
            hits += u64::from(at_least_observed(sum_a));
        });
        return PermutationTest { difference: signed, p_value: hits as f64 / splits as f64, exact: true };
    }
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut scratch: Vec<Vec<f64>> = mixed.iter().map(|(pooled, _)| pooled.clone()).collect();
    let mut hits = 0usize;
    for _ in 0..PERMUTATION_RESAMPLES {
        let mut sum_a = fixed;
        for (values, (_, k)) in scratch.iter_mut().zip(&mixed) {
            // A partial Fisher-Yates shuffle: the first k values are a uniform random subset.
            for i in 0..*k {
                let j = rng.random_range(i..values.len());
                values.swap(i, j);
                sum_a += values[i];
            }
        }
        hits += usize::from(at_least_observed(sum_a));
    }
    PermutationTest { difference: signed, p_value: (1 + hits) as f64 / (1 + PERMUTATION_RESAMPLES) as f64, exact: false }
}

/// `n` choose `k`, or `None` past `u64`.
fn binomial(n: usize, k: usize) -> Option<u64> {
    let k = k.min(n - k) as u64;
    (0..k).try_fold(1u64, |c, i| c.checked_mul(n as u64 - i).map(|c| c / (i + 1)))
}

/// Calls `f` with the sum of each `k`-element subset of `values` (by position).
fn for_each_subset_sum(values: &[f64], k: usize, f: &mut impl FnMut(f64)) {
    fn walk(values: &[f64], k: usize, from: usize, sum: f64, f: &mut impl FnMut(f64)) {
        if k == 0 {
            return f(sum);
        }
        for i in from..=values.len() - k {
            walk(values, k - 1, i + 1, sum + values[i], f);
        }
    }
    walk(values, k, 0, 0.0, f)
}

/// Calls `f` with `start` plus one value from each of `lists`, for every such choice.
fn for_each_combination_sum(lists: &[Vec<f64>], start: f64, f: &mut impl FnMut(f64)) {
    match lists.split_first() {
        None => f(start),
        Some((first, rest)) => {
            for &value in first {
                for_each_combination_sum(rest, start + value, f);
            }
        }
    }
}

/// Probability of improvement, as `rliable` computes it per task and averages over tasks: in
/// each stratum holding both groups, the chance that a random run of `a` scores above a random
/// run of `b`, ties counting half (the Mann-Whitney U statistic over `|a| |b|`); the mean over
/// those strata. 0.5 means neither is better.
///
/// # Panics
/// If no stratum holds both groups.
pub fn probability_of_improvement(strata: &[Stratum]) -> f64 {
    let per_stratum: Vec<f64> = strata
        .iter()
        .filter(|s| !s.a.is_empty() && !s.b.is_empty())
        .map(|s| {
            let wins: f64 =
                s.a.iter()
                    .flat_map(|x| {
                        s.b.iter().map(move |y| {
                            if x > y {
                                1.0
                            } else if x == y {
                                0.5
                            } else {
                                0.0
                            }
                        })
                    })
                    .sum();
            wins / (s.a.len() * s.b.len()) as f64
        })
        .collect();
    assert!(!per_stratum.is_empty(), "the probability of improvement needs a stratum with both groups");
    mean(&per_stratum)
}

/// Holm's step-down adjustment of a family of p-values (Holm 1979), in their order: the `k`-th
/// smallest (from 0) of `m` is multiplied by `m - k`, raised to at least the adjusted value before
/// it, and capped at 1. Calling every test with an adjusted p below α significant keeps the
/// chance of any false call among the `m` at most α, whatever their dependence.
pub fn holm_adjusted(p_values: &[f64]) -> Vec<f64> {
    let m = p_values.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&i, &j| p_values[i].total_cmp(&p_values[j]));
    let mut adjusted = vec![0.0; m];
    let mut running_max: f64 = 0.0;
    for (k, &i) in order.iter().enumerate() {
        running_max = running_max.max(((m - k) as f64 * p_values[i]).min(1.0));
        adjusted[i] = running_max;
    }
    adjusted
}

/// A group as published: the mean, the sample standard deviation (n - 1) and the number of runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    /// Mean over the runs.
    pub mean: f64,
    /// Sample standard deviation over the runs.
    pub std: f64,
    /// Runs.
    pub n: usize,
}

/// Welch's t-test of two means from their summaries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WelchTest {
    /// `a`'s mean minus `b`'s.
    pub difference: f64,
    /// The t statistic.
    pub t: f64,
    /// Welch-Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided p-value.
    pub p_value: f64,
}

/// Welch's unequal-variances t-test of `a`'s mean against `b`'s, from summaries alone: the test
/// to compare with a published mean ± std (Henderson et al. 2018, "Deep Reinforcement Learning
/// that Matters", compare results so). `t = (m_a - m_b) / se` with `se^2 = s_a^2/n_a + s_b^2/n_b`
/// and `df = se^4 / ((s_a^2/n_a)^2/(n_a-1) + (s_b^2/n_b)^2/(n_b-1))`. `None` when a group has
/// fewer than 2 runs or both spreads are 0 (no variance to test against).
pub fn welch_t_test(a: Summary, b: Summary) -> Option<WelchTest> {
    if a.n < 2 || b.n < 2 {
        return None;
    }
    let (va, vb) = (a.std.powi(2) / a.n as f64, b.std.powi(2) / b.n as f64);
    let se2 = va + vb;
    if se2 <= 0.0 || !se2.is_finite() {
        return None;
    }
    let difference = a.mean - b.mean;
    let t = difference / se2.sqrt();
    let df = se2.powi(2) / (va.powi(2) / (a.n - 1) as f64 + vb.powi(2) / (b.n - 1) as f64);
    Some(WelchTest { difference, t, df, p_value: student_t_two_sided_p(t, df) })
}

/// `P(|T| >= |t|)` for Student's t with `df` degrees of freedom (any real `df > 0`):
/// `I_x(df/2, 1/2)` at `x = df / (df + t^2)`, the regularized incomplete beta function.
pub fn student_t_two_sided_p(t: f64, df: f64) -> f64 {
    regularized_incomplete_beta(df / (df + t * t), df / 2.0, 0.5)
}

/// `I_x(a, b)` by its continued fraction (Numerical Recipes, 3rd ed., 6.4: `betai`/`betacf`,
/// modified Lentz), using the symmetry `I_x(a, b) = 1 - I_{1-x}(b, a)` where it converges faster.
fn regularized_incomplete_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_continued_fraction(x, a, b) / a
    } else {
        1.0 - front * beta_continued_fraction(1.0 - x, b, a) / b
    }
}

/// The continued fraction of [`regularized_incomplete_beta`], to a relative 1e-15.
fn beta_continued_fraction(x: f64, a: f64, b: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    d = 1.0 / if d.abs() < TINY { TINY } else { d };
    let mut h = d;
    for m in 1..=300 {
        let m = m as f64;
        let m2 = 2.0 * m;
        for coefficient in [m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))] {
            d = 1.0 + coefficient * d;
            d = 1.0 / if d.abs() < TINY { TINY } else { d };
            c = 1.0 + coefficient / c;
            c = if c.abs() < TINY { TINY } else { c };
            h *= d * c;
        }
        if (d * c - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// `ln Γ(x)` for `x > 0` by the Lanczos approximation (g = 7, 9 coefficients; relative error
/// below 1e-15), with the reflection formula below 0.5.
fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const COEFFICIENTS: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let sum = COEFFICIENTS[1..].iter().enumerate().fold(COEFFICIENTS[0], |sum, (i, c)| sum + c / (x + i as f64 + 1.0));
    let t = x + G + 0.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_gamma_matches_factorials_and_the_half() {
        for (x, gamma) in
            [(1.0, 1.0), (2.0, 1.0), (5.0, 24.0), (10.0, 362_880.0), (0.5, std::f64::consts::PI.sqrt()), (2.5, 0.75 * std::f64::consts::PI.sqrt())]
        {
            assert!((ln_gamma(x) - f64::ln(gamma)).abs() < 1e-12, "ln Γ({x})");
        }
    }

    #[test]
    fn student_t_p_values_match_closed_forms_and_tables() {
        // df 1 is Cauchy: P(|T| >= 1) = 1/2. df 2: P(|T| >= t) = 1 - t / sqrt(2 + t^2).
        assert!((student_t_two_sided_p(1.0, 1.0) - 0.5).abs() < 1e-12);
        for t in [0.5, 2.0, 7.0] {
            assert!((student_t_two_sided_p(t, 2.0) - (1.0 - t / (2.0 + t * t).sqrt())).abs() < 1e-12, "df 2, t {t}");
        }
        // The tables' two-sided 5% points: 2.570582 (df 5), 2.228139 (df 10), 2.042272 (df 30);
        // towards the normal's 1.959964 as df grows.
        for (t, df) in [(2.570_581_836, 5.0), (2.228_138_852, 10.0), (2.042_272_456, 30.0)] {
            assert!((student_t_two_sided_p(t, df) - 0.05).abs() < 1e-8, "df {df}");
        }
        assert!((student_t_two_sided_p(1.959_963_985, 1e5) - 0.05).abs() < 1e-4);
        assert_eq!(student_t_two_sided_p(0.0, 4.0), 1.0);
        assert!((student_t_two_sided_p(-2.0, 2.0) - student_t_two_sided_p(2.0, 2.0)).abs() < 1e-15, "two-sided");
    }

    #[test]
    fn welch_t_test_by_hand() {
        // se^2 = 4/4 + 9/5 = 2.8, t = 2 / sqrt(2.8), df = 2.8^2 / (1/3 + 1.8^2/4) = 7.84 / 1.143333.
        let test = welch_t_test(Summary { mean: 10.0, std: 2.0, n: 4 }, Summary { mean: 8.0, std: 3.0, n: 5 }).unwrap();
        assert!((test.difference - 2.0).abs() < 1e-12);
        assert!((test.t - 2.0 / 2.8_f64.sqrt()).abs() < 1e-12);
        assert!((test.df - 7.84 / (1.0 / 3.0 + 0.81)).abs() < 1e-12);
        assert!((test.p_value - student_t_two_sided_p(test.t, test.df)).abs() < 1e-15);
        assert!(test.p_value > 0.2 && test.p_value < 0.3, "t 1.2 on ~7 df: {}", test.p_value);
        assert_eq!(welch_t_test(Summary { mean: 1.0, std: 1.0, n: 1 }, Summary { mean: 0.0, std: 1.0, n: 5 }), None, "one run");
        assert_eq!(welch_t_test(Summary { mean: 1.0, std: 0.0, n: 3 }, Summary { mean: 0.0, std: 0.0, n: 5 }), None, "no spread");
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn trailing_average_uses_the_last_up_to_window_values() {
        let s = trailing_average(&[1.0, 2.0, 3.0, 4.0, 5.0], 3);
        // 1, (1+2)/2, (1+2+3)/3, (2+3+4)/3, (3+4+5)/3
        assert_eq!(s, [1.0, 1.5, 2.0, 3.0, 4.0]);
        assert_eq!(trailing_average(&[4.0, -2.0], 1), [4.0, -2.0], "window 1 is the raw curve");
        assert!(trailing_average(&[], 10).is_empty());
    }

    #[test]
    fn max_average_return_ignores_a_single_spike() {
        // A spike of 100 in a flat curve of 0 shows as 100 / 10 once averaged over 10 evaluations.
        let mut curve = vec![0.0; 20];
        curve[12] = 100.0;
        assert!(close(max_average_return(&curve, 10), 10.0));
        assert!(close(max_average_return(&curve, 1), 100.0));
        // Early, the partial windows would give 100 / 2; only full windows count.
        curve[12] = 0.0;
        curve[1] = 100.0;
        assert!(close(max_average_return(&curve, 10), 10.0));
    }

    #[test]
    fn max_average_return_of_a_short_curve_is_its_mean() {
        assert!(close(max_average_return(&[1.0, 2.0, 6.0], 10), 3.0));
        assert!(close(max_average_return(&[1.0, 2.0, 6.0, 7.0], 2), 6.5));
    }

    #[test]
    fn mean_and_population_std() {
        assert!(close(mean(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]), 5.0));
        assert!(close(std(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]), 2.0));
        assert_eq!(std(&[3.0]), 0.0);
    }

    #[test]
    fn interquartile_mean_trims_a_quarter_from_each_end_like_scipy() {
        // n = 5: floor(1.25) = 1 value cut from each end, mean of 2, 3, 4.
        assert!(close(interquartile_mean(&[5.0, 1.0, 100.0, 3.0, 2.0]), (2.0 + 3.0 + 5.0) / 3.0));
        // n = 8: 2 cut from each end.
        assert!(close(interquartile_mean(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 80.0]), 4.5));
        // n = 3: nothing cut.
        assert!(close(interquartile_mean(&[1.0, 2.0, 6.0]), 3.0));
    }

    #[test]
    fn percentile_interpolates_linearly_like_numpy() {
        let v = [10.0, 0.0, 30.0, 20.0];
        assert!(close(percentile(&v, 0.0), 0.0));
        assert!(close(percentile(&v, 100.0), 30.0));
        assert!(close(percentile(&v, 50.0), 15.0));
        assert!(close(percentile(&v, 2.5), 0.75), "rank 0.075 of 3 between 0 and 10");
    }

    #[test]
    fn bootstrap_of_identical_scores_is_a_point_and_resamples_within_tasks() {
        let ci = stratified_bootstrap(&[vec![7.0; 5]], interquartile_mean, 200, 0.95, 0);
        assert_eq!(ci, Interval { estimate: 7.0, low: 7.0, high: 7.0 });
        // Stratified: each task keeps its own size in every resample, so with one value per
        // task every resample is the data itself.
        let ci = stratified_bootstrap(&[vec![1.0], vec![5.0], vec![9.0]], mean, 200, 0.95, 0);
        assert_eq!(ci, Interval { estimate: 5.0, low: 5.0, high: 5.0 });
        // Which bootstrap_interval does not call an interval.
        let none = bootstrap_interval(&[vec![1.0], vec![5.0], vec![9.0]], mean, 200, 0.95, 0);
        assert!(none.estimate == 5.0 && !none.is_defined(), "{none:?}");
        assert_eq!(none.bracket(3, |x| format!("{x}")), "[no interval: one run per stratum]");
        assert_eq!(bootstrap_interval(&[vec![4.0]], mean, 200, 0.95, 0).bracket(1, |x| format!("{x}")), "[no interval: one run]");
        // One stratum of two runs is enough to resample.
        let some = bootstrap_interval(&[vec![1.0], vec![5.0, 7.0]], mean, 200, 0.95, 0);
        assert_eq!(some, stratified_bootstrap(&[vec![1.0], vec![5.0, 7.0]], mean, 200, 0.95, 0));
        assert!(some.is_defined() && some.low < some.high, "{some:?}");
        assert_eq!(some.bracket(3, |x| format!("{x:.1}")), format!("[{:.1}, {:.1}]", some.low, some.high));
        let a = stratified_bootstrap(&[vec![1.0, 2.0, 3.0, 10.0]], mean, 500, 0.95, 3);
        assert_eq!(a, stratified_bootstrap(&[vec![1.0, 2.0, 3.0, 10.0]], mean, 500, 0.95, 3), "seeded");
        assert!(a.low < a.estimate && a.estimate < a.high, "{a:?}");
    }

    /// Coverage: over many data sets drawn from a known distribution, the 95% interval should
    /// contain the distribution's true IQM about 95% of the time.
    fn coverage(draw: impl Fn(&mut Pcg64, usize) -> f64, true_iqm: f64, tasks: usize, runs: usize) -> f64 {
        let trials = 200;
        let mut rng = Pcg64::seed_from_u64(42);
        let covered = (0..trials)
            .filter(|&trial| {
                let data: Vec<Vec<f64>> = (0..tasks).map(|t| (0..runs).map(|_| draw(&mut rng, t)).collect()).collect();
                let ci = stratified_bootstrap(&data, interquartile_mean, 1000, 0.95, trial as u64);
                ci.low <= true_iqm && true_iqm <= ci.high
            })
            .count();
        covered as f64 / trials as f64
    }

    #[test]
    fn bootstrap_interval_covers_the_true_iqm_of_a_stratified_uniform_mixture() {
        // Task t draws from U(t, t + 1); the pooled scores of 3 tasks are U(0, 3), whose IQM (the
        // mean between the quartiles 0.75 and 2.25) is 1.5.
        let rate = coverage(|rng, t| t as f64 + rng.random::<f64>(), 1.5, 3, 12);
        assert!((0.90..=0.99).contains(&rate), "coverage {rate}");
    }

    #[test]
    fn bootstrap_interval_covers_the_true_iqm_of_a_skewed_distribution() {
        // Exp(1): quartiles ln(4/3) and ln 4; IQM = 2 [(q1 + 1) e^-q1 - (q3 + 1) e^-q3].
        let (q1, q3) = ((4.0f64 / 3.0).ln(), 4.0f64.ln());
        let true_iqm = 2.0 * ((q1 + 1.0) * (-q1).exp() - (q3 + 1.0) * (-q3).exp());
        assert!((true_iqm - 0.738_38).abs() < 1e-4, "{true_iqm}");
        let rate = coverage(|rng, _| -(1.0 - rng.random::<f64>()).ln(), true_iqm, 2, 20);
        assert!((0.90..=0.99).contains(&rate), "coverage {rate}");
    }

    fn stratum(a: &[f64], b: &[f64]) -> Stratum {
        Stratum { a: a.to_vec(), b: b.to_vec() }
    }

    #[test]
    fn exact_permutation_test_counts_splits_by_hand() {
        // {1,2,3} vs {4,5,6}: of the 20 splits, only the observed one and its mirror are 3 apart.
        let t = permutation_test(&[stratum(&[1.0, 2.0, 3.0], &[4.0, 5.0, 6.0])], 0);
        assert!(t.exact && close(t.p_value, 2.0 / 20.0), "{t:?}");
        // {1,3} vs {2,4}: differences over the 6 splits are -2, -1, 0, 0, 1, 2; |observed| = 1.
        let t = permutation_test(&[stratum(&[1.0, 3.0], &[2.0, 4.0])], 0);
        assert!(close(t.p_value, 4.0 / 6.0), "{t:?}");
        // Identical groups: every split is as far as the observed 0.
        assert!(close(permutation_test(&[stratum(&[5.0, 5.0], &[5.0])], 0).p_value, 1.0));
        // Unequal sizes: {10} vs {0, 1, 2}, 4 splits; |10 - 1| = 9 only for the observed one.
        assert!(close(permutation_test(&[stratum(&[10.0], &[0.0, 1.0, 2.0])], 0).p_value, 0.25));
    }

    #[test]
    fn binomials_and_subset_sums() {
        assert_eq!(binomial(20, 10), Some(184_756));
        assert_eq!(binomial(5, 0), Some(1));
        assert_eq!(binomial(200, 100), None);
        let mut sums = Vec::new();
        for_each_subset_sum(&[1.0, 2.0, 4.0], 2, &mut |s| sums.push(s));
        assert_eq!(sums, [3.0, 5.0, 6.0]);
    }

    #[test]
    fn a_stratum_with_one_group_shifts_the_means_and_keeps_the_test_exact() {
        // The run in a stratum of its own stays in `a`: {1, 2, 3} + {9} vs {4, 5, 6}; relabelling
        // the first stratum gives differences (s + 9) / 4 - (21 - s) / 3 for its subset sums s.
        let t = permutation_test(&[stratum(&[1.0, 2.0, 3.0], &[4.0, 5.0, 6.0]), stratum(&[9.0], &[])], 0);
        assert!(t.exact, "{t:?}");
        // With subset sum s in a: (7s - 57) / 12, observed (s = 6) -1.25. |7s - 57| >= 15 for
        // s = 6 (one subset) and s >= 11 (10 of the 20 subsets, by the symmetry s <-> 21 - s).
        assert!(close(t.p_value, 11.0 / 20.0), "{t:?}");
    }

    #[test]
    fn monte_carlo_permutation_test_matches_the_normal_approximation() {
        // 26 vs 26: C(52, 26) splits, far past EXACT_PERMUTATIONS.
        let a: Vec<f64> = (0..26).map(|i| (i as f64 * 1.3).sin() * 10.0 + 3.0).collect();
        let b: Vec<f64> = (0..26).map(|i| (i as f64 * 0.7).cos() * 10.0).collect();
        let mc = permutation_test(&[stratum(&a, &b)], 1);
        assert!(!mc.exact);
        // The permutation distribution of a difference of means is nearly normal here, with the
        // pooled variance (ddof 1) times 1/26 + 1/26.
        let pooled: Vec<f64> = a.iter().chain(&b).copied().collect();
        let variance = std(&pooled).powi(2) * 52.0 / 51.0;
        let z = (mean(&a) - mean(&b)).abs() / (variance * 2.0 / 26.0).sqrt();
        let normal_p = erfc(z / std::f64::consts::SQRT_2);
        assert!(normal_p > 0.01 && normal_p < 0.5, "the data should give a middling p, got {normal_p}");
        assert!((mc.p_value - normal_p).abs() < 0.02, "Monte Carlo {} vs normal approximation {normal_p}", mc.p_value);
        assert_eq!(mc, permutation_test(&[stratum(&a, &b)], 1), "seeded");
    }

    /// erfc by Abramowitz and Stegun 7.1.26 (error below 1.5e-7), for the test above.
    fn erfc(x: f64) -> f64 {
        let t = 1.0 / (1.0 + 0.327_591_1 * x);
        let poly = t * (0.254_829_592 + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
        poly * (-x * x).exp()
    }

    #[test]
    fn stratified_permutation_test_relabels_within_strata_only() {
        // Each stratum's a beats its b by 1, but the strata sit 100 apart: exchanging labels
        // within strata can only flip each pair, so of the 2^3 relabellings only the observed
        // one and its mirror reach |difference| 1. Pooled without strata, the 100s would drown it.
        let strata = [stratum(&[1.0], &[0.0]), stratum(&[101.0], &[100.0]), stratum(&[201.0], &[200.0])];
        let t = permutation_test(&strata, 3);
        assert!(t.exact && close(t.p_value, 0.25), "{t:?}");
        // Past EXACT_PERMUTATIONS relabellings (here 2^21), the Monte Carlo estimate: the same
        // pairs, 21 of them, a beating b by 1 in each, 2 of the 2^21 relabellings as far.
        let many: Vec<Stratum> = (0..21).map(|i| stratum(&[100.0 * f64::from(i) + 1.0], &[100.0 * f64::from(i)])).collect();
        let t = permutation_test(&many, 3);
        assert!(!t.exact && close(t.p_value, 1.0 / (1.0 + PERMUTATION_RESAMPLES as f64)), "{t:?}");
        let pooled = permutation_test(&[stratum(&[1.0, 101.0, 201.0], &[0.0, 100.0, 200.0])], 0);
        assert!(pooled.exact && close(pooled.p_value, 14.0 / 20.0), "{pooled:?}");
    }

    #[test]
    fn holm_multiplies_the_sorted_p_values_by_m_minus_rank_and_keeps_them_monotone() {
        // Sorted: 0.01 * 4 = 0.04, 0.02 * 3 = 0.06, 0.03 * 2 = 0.06, 0.5 * 1 = 0.5; in input order.
        assert_eq!(holm_adjusted(&[0.03, 0.5, 0.01, 0.02]), [0.06, 0.5, 0.04, 0.06]);
        // 0.04 * 2 = 0.08 would fall below the first's 0.09: raised to it. Capped at 1.
        let adjusted = holm_adjusted(&[0.03, 0.04, 0.04]);
        assert!(adjusted.iter().zip([0.09, 0.09, 0.09]).all(|(a, b)| (a - b).abs() < 1e-12), "{adjusted:?}");
        assert_eq!(holm_adjusted(&[0.6, 0.9]), [1.0, 1.0]);
        assert_eq!(holm_adjusted(&[0.2]), [0.2], "one test: unchanged");
        assert!(holm_adjusted(&[]).is_empty());
    }

    #[test]
    fn probability_of_improvement_counts_ties_half_and_averages_strata() {
        assert!(close(probability_of_improvement(&[stratum(&[3.0, 1.0], &[2.0, 2.0])]), 0.5));
        assert!(close(probability_of_improvement(&[stratum(&[3.0], &[2.0, 3.0, 4.0])]), (1.0 + 0.5) / 3.0));
        // Strata weigh equally whatever their sizes; a stratum with one group is left out.
        let strata = [stratum(&[1.0], &[0.0]), stratum(&[0.0, 0.0], &[1.0, 1.0]), stratum(&[5.0], &[])];
        assert!(close(probability_of_improvement(&strata), 0.5));
    }
}
