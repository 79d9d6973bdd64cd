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

#[cfg(test)]
mod tests {
    use super::*;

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
}
