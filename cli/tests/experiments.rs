//! The experiment commands end to end: `d2q report` on synthetic run directories whose numbers
//! are worked out by hand, `d2q plot` writing PNG and SVG, a small `d2q sweep` on Pendulum-v1 run
//! twice, the paper's sweep file, and bad input (one-line errors, nothing written).

use d2q_framework::config;
use d2q_framework::run::dir_lock::DirLock;
use d2q_framework::trainer::{self, TrainOptions};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Output;

mod common;
use common::{assert_one_line_error, d2q, snapshot, spawn_d2q, wait_for_checkpoint, wait_until};

fn stdout(out: &Output) -> String {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone()).unwrap()
}

/// Writes a run directory as the trainer would: config.toml and eval.csv with `returns` at steps
/// 0, 5, 10, ... (eval_every = 5).
fn synthetic_run(dir: &Path, algo: &str, env: &str, seed: u64, returns: &[f64], extra_config: &str) -> PathBuf {
    fs::create_dir_all(dir).unwrap();
    let steps = 5 * (returns.len() as u64 - 1);
    let config = format!("algo = \"{algo}\"\nenv = \"{env}\"\nsteps = {steps}\nseed = {seed}\neval_every = 5\n{extra_config}");
    fs::write(dir.join("config.toml"), config).unwrap();
    let rows: String = returns.iter().enumerate().map(|(i, r)| format!("{},{r},0,1\n", 5 * i)).collect();
    fs::write(dir.join("eval.csv"), format!("step,return_mean,return_std,length_mean\n{rows}")).unwrap();
    dir.to_owned()
}

/// Hopper-v5: D2Q with 5 seeds (curves 10 i + c, seed 0 with a spike of 500 at i = 3) and TD3
/// with 3 flat seeds; Reacher-v5: one D2Q seed.
fn synthetic_table(root: &Path) -> Vec<String> {
    let mut dirs = Vec::new();
    for (seed, offset) in [0.0, 10.0, 20.0, 30.0, 100.0].into_iter().enumerate() {
        let mut curve: Vec<f64> = (0..12).map(|i| 10.0 * i as f64 + offset).collect();
        if seed == 0 {
            curve[3] = 500.0;
        }
        dirs.push(synthetic_run(&root.join(format!("d2q-hopper-{seed}")), "d2q", "Hopper-v5", seed as u64, &curve, ""));
    }
    for (seed, level) in [100.0, 120.0, 140.0].into_iter().enumerate() {
        dirs.push(synthetic_run(&root.join(format!("td3-hopper-{seed}")), "td3", "Hopper-v5", seed as u64, &[level; 12], ""));
    }
    let reacher: Vec<f64> = (0..12).map(|i| -10.0 + 0.5 * i as f64).collect();
    dirs.push(synthetic_run(&root.join("d2q-reacher-0"), "d2q", "Reacher-v5", 0, &reacher, ""));
    dirs.into_iter().map(|d| d.to_str().unwrap().to_owned()).collect()
}

#[test]
fn report_gives_the_hand_worked_numbers_of_synthetic_runs() {
    let dir = tempfile::tempdir().unwrap();
    let runs = synthetic_table(dir.path());
    let mut args: Vec<&str> = vec!["report"];
    args.extend(runs.iter().map(String::as_str));
    args.extend(["--out", "table.md"]);
    let printed = stdout(&d2q(&args, dir.path()));
    assert!(printed.contains("table.md") && printed.contains("table.csv"), "{printed}");

    // D2Q on Hopper, max average return (full windows of 10 of the 12 evaluations):
    //   seed 0: windows end at i = 9, 10, 11: (450 - 30 + 500) / 10 = 92, 102, 112 -> 112
    //           (a partial window at i = 3 would have given 530 / 4 = 132.5)
    //   seeds 1-4: 10 * mean(2..=11) + c = 65 + c -> 75, 85, 95, 165
    //   mean 532 / 5 = 106.4; population std sqrt(5039.2 / 5) = 31.7465
    //   IQM: sorted 75 85 95 112 165, one cut from each end -> (85 + 95 + 112) / 3 = 97.333
    //   final returns 110 120 130 140 210: mean 142, std sqrt(6280 / 5) = 35.4401
    // TD3 on Hopper: flat 100, 120, 140: mean 120 (the best), std sqrt(800 / 3) = 16.3299, IQM 120
    //   (3 runs, nothing cut); every bootstrap resample is a mean of 3 draws, and 1/27 of them
    //   (more than 2.5%) are all 100 or all 140, so the 95% interval is [100, 140] exactly.
    // D2Q on Reacher: -10 + 0.5 i, last full window -10 + 0.5 * 6.5 = -6.75, final -4.5.
    let csv = fs::read_to_string(dir.path().join("table.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows[0].join(","), "label,env,seeds,max_average_mean,max_average_std,final_mean,final_std,iqm,iqm_low,iqm_high,best,fail_below,failures");
    let row = |label: &str, env: &str| rows.iter().find(|r| r[0] == label && r[1] == env).unwrap_or_else(|| panic!("{label} {env} in {csv}"));
    // An empty interval end (NaN): a cell of one run has no interval.
    let numbers = |r: &Vec<&str>| -> Vec<f64> { r[3..10].iter().map(|v| if v.is_empty() { f64::NAN } else { v.parse().unwrap() }).collect() };
    let close = |a: f64, b: f64| (a - b).abs() < 1e-3;

    let d2q_hopper = row("d2q", "Hopper-v5");
    assert_eq!((d2q_hopper[2], d2q_hopper[10]), ("5", "false"));
    let n = numbers(d2q_hopper);
    for (got, want) in n[..5].iter().zip([106.4, 31.7465, 142.0, 35.4401, 97.3333]) {
        assert!(close(*got, want), "{got} vs {want}: {d2q_hopper:?}");
    }
    assert!(75.0 <= n[5] && n[5] < n[4] && n[4] < n[6] && n[6] <= 165.0, "interval around the IQM within the scores: {d2q_hopper:?}");

    let td3 = row("td3", "Hopper-v5");
    assert_eq!((td3[2], td3[10]), ("3", "true"));
    for (got, want) in numbers(td3).iter().zip([120.0, 16.3299, 120.0, 16.3299, 120.0, 100.0, 140.0]) {
        assert!(close(*got, want), "{got} vs {want}: {td3:?}");
    }
    let reacher = numbers(row("d2q", "Reacher-v5"));
    assert!(close(reacher[0], -6.75) && close(reacher[1], 0.0) && close(reacher[2], -4.5), "{reacher:?}");
    assert!(close(reacher[4], -6.75) && reacher[5].is_nan() && reacher[6].is_nan(), "one run: its IQM, no interval: {reacher:?}");
    assert_eq!(rows.len(), 4, "three cells: {csv}");

    let markdown = fs::read_to_string(dir.path().join("table.md")).unwrap();
    let lines: Vec<&str> = markdown.lines().collect();
    let first_table = lines.iter().position(|l| l.starts_with("| |")).unwrap();
    assert_eq!(lines[first_table], "| | Hopper-v5 | Reacher-v5 |");
    assert_eq!(lines[first_table + 2], "| d2q | 106.40 ± 31.75 | **-6.75 ± 0.00** (n=1) |");
    assert_eq!(lines[first_table + 3], "| td3 | **120.00 ± 16.33** (n=3) | – |");
    assert!(markdown.contains("| d2q | **142.00 ± 35.44** | **-4.50 ± 0.00** (n=1) |"), "final return: D2Q best on Hopper:\n{markdown}");
    assert!(markdown.contains("| td3 | **120.00 [100.00, 140.00]** (n=3) | – |"), "IQM table:\n{markdown}");
    assert!(markdown.contains("| **-6.75 [no interval: one run]** (n=1) |"), "IQM of one run:\n{markdown}");

    // Without --out the Markdown goes to stdout, and the same numbers come out again (seeded).
    let mut args: Vec<&str> = vec!["report"];
    args.extend(runs.iter().map(String::as_str));
    assert_eq!(stdout(&d2q(&args, dir.path())), markdown);
    assert!(!markdown.contains("## Failures"), "no failure table without --fail-below");
    // The IQM with its interval as a figure: a panel per env, a row per label with its runs.
    let mut plot: Vec<&str> = vec!["plot", "--intervals", "--out", "iqm"];
    plot.extend(runs.iter().map(String::as_str));
    let out = d2q(&plot, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let svg = fs::read_to_string(dir.path().join("iqm.svg")).unwrap();
    for text in ["Hopper-v5", "Reacher-v5", "d2q (n=5)", "td3 (n=3)", "d2q (n=1)", "IQM of the max average return"] {
        assert!(svg.contains(text), "{text} in the figure");
    }
    assert!(png_facts(&dir.path().join("iqm.png"), [255, 127, 14]).3, "td3's interval [100, 140] is drawn");

    // Failures: runs whose best evaluation stays under the env's threshold. D2Q on Hopper: the
    // best evaluations are 500, 120, 130, 140 and 210, so one is under 125; TD3's 100 and 120
    // are; D2Q's best on Reacher, -4.5, is not under -5.
    args.extend(["--fail-below", "125", "--fail-below", "Reacher-v5=-5"]);
    let markdown = stdout(&d2q(&args, dir.path()));
    assert!(markdown.contains("| d2q | **1/5 (< 125)** | **0/1 (< -5)** (n=1) |"), "{markdown}");
    assert!(markdown.contains("| td3 | 2/3 (< 125) (n=3) | – |"), "{markdown}");
    args.push("--csv");
    let csv = stdout(&d2q(&args, dir.path()));
    assert!(csv.lines().any(|l| l.starts_with("td3,Hopper-v5,3,") && l.ends_with(",125,2")), "{csv}");
    let out = d2q(&["report", &runs[0], "--fail-below", "Hopper-v5=lots"], dir.path());
    assert_one_line_error(&out, &["--fail-below", "ENV=RETURN"]);
}

#[test]
fn report_says_which_cpu_kinds_each_cell_trained_on_and_notes_a_mix() {
    let dir = tempfile::tempdir().unwrap();
    let runs = synthetic_table(dir.path());
    let xeon = "Intel(R) Xeon(R) Processor @ 2.00GHz, 2 logical CPUs, flags: avx2 avx512f";
    for (run, cpu) in runs.iter().zip([xeon, xeon, "AMD EPYC 7B13, 2 logical CPUs, flags: avx2"]) {
        fs::write(Path::new(run).join("machine.log"), format!("step 0: d2q 0.1.0, {cpu}\n")).unwrap();
    }
    let mut args: Vec<&str> = vec!["report"];
    args.extend(runs.iter().map(String::as_str));
    let out = d2q(&args, dir.path());
    let markdown = stdout(&out);
    assert!(markdown.contains("| Intel(R) Xeon(R) Processor @ 2.00GHz, flags: avx2 avx512f | 2 | d2q on Hopper-v5: 2 |"), "{markdown}");
    assert!(markdown.contains("| AMD EPYC 7B13, flags: avx2 | 1 | d2q on Hopper-v5: 1 |"), "{markdown}");
    assert!(
        markdown.contains("| not recorded (trained before d2q wrote machine.log) | 6 | d2q on Hopper-v5: 2; td3 on Hopper-v5: 3; d2q on Reacher-v5: 1 |"),
        "{markdown}"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("note: the runs trained on 2 CPU kinds or d2q builds"), "{stderr}");

    fs::write(Path::new(&runs[0]).join("machine.log"), "step 0: somewhere\n").unwrap();
    assert_one_line_error(&d2q(&args, dir.path()), &["machine.log: line 1", "delete it"]);
}

/// Decodes a PNG: (width, height, number of distinct colours, whether `colour` occurs).
fn png_facts(path: &Path, colour: [u8; 3]) -> (u32, u32, usize, bool) {
    let decoder = png::Decoder::new(std::io::BufReader::new(fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut pixels).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    let pixels = &pixels[..info.buffer_size()];
    let mut colours: Vec<[u8; 3]> = pixels.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
    let has = colours.contains(&colour);
    colours.sort();
    colours.dedup();
    (info.width, info.height, colours.len(), has)
}

#[test]
fn plot_writes_a_valid_png_and_svg_of_the_learning_curves() {
    let dir = tempfile::tempdir().unwrap();
    let runs = synthetic_table(dir.path());
    let mut args: Vec<&str> = vec!["plot"];
    args.extend(runs.iter().map(String::as_str));
    args.extend(["--out", "figures/curves.png"]);
    let printed = stdout(&d2q(&args, dir.path()));
    assert!(printed.contains("figures/curves.png") && printed.contains("figures/curves.svg"), "{printed}");
    assert!(!dir.path().join("figures/curves-lambda.png").exists(), "no lambda grid, no ablation plot");

    // Two envs: two 560x420 panels side by side; D2Q is the first colour (tab10 blue), TD3 the second.
    let (width, height, colours, has_blue) = png_facts(&dir.path().join("figures/curves.png"), [31, 119, 180]);
    assert_eq!((width, height), (1120, 420));
    assert!(colours > 50, "lines, shaded bands and anti-aliased text, not a blank image: {colours} colours");
    assert!(has_blue, "the first line's colour is drawn");
    assert!(png_facts(&dir.path().join("figures/curves.png"), [255, 127, 14]).3, "the second line's colour is drawn");

    let svg = fs::read_to_string(dir.path().join("figures/curves.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{}", &svg[..svg.len().min(200)]);
    for text in ["Hopper-v5", "Reacher-v5", "d2q (n=5)", "td3 (n=3)", "environment steps", "<polyline", "<polygon"] {
        assert!(svg.contains(text), "`{text}` in the SVG");
    }
}

/// A folder of studies, each a folder of run folders (as docs/results/ is), reports as one table.
#[test]
fn report_finds_runs_in_nested_folders() {
    let dir = tempfile::tempdir().unwrap();
    for (study, algo) in [("a/sb3", "sb3-td3"), ("b/runs", "td3")] {
        for seed in 0..2u64 {
            synthetic_run(&dir.path().join(format!("results/{study}/{algo}-{seed}")), algo, "Hopper-v5", seed, &[1.0; 12], "");
        }
    }
    let csv = stdout(&d2q(&["report", "results", "--csv"], dir.path()));
    for algo in ["sb3-td3", "td3"] {
        assert!(csv.lines().any(|l| l.starts_with(&format!("{algo},Hopper-v5,2,"))), "{csv}");
    }
}

/// `--seeds` draws every run as a thin line instead of the ± std band.
#[test]
fn plot_with_seeds_draws_every_run_and_no_band() {
    let dir = tempfile::tempdir().unwrap();
    let runs = synthetic_table(dir.path());
    // (thin translucent lines, whether a band is drawn)
    let drawn = |extra: &[&str], name: &str| {
        let mut args: Vec<&str> = vec!["plot"];
        args.extend(runs.iter().map(String::as_str));
        args.extend(["--out", name]);
        args.extend(extra);
        stdout(&d2q(&args, dir.path()));
        let svg = fs::read_to_string(dir.path().join(format!("{name}.svg"))).unwrap();
        (svg.matches("<polyline fill=\"none\" opacity=\"0.45\"").count(), svg.contains("<polygon"))
    };
    assert_eq!(drawn(&[], "mean"), (0, true), "the mean and its band");
    assert_eq!(drawn(&["--seeds"], "seeds"), (runs.len(), false), "one thin line per run, no band");
}

/// A tiny D2Q config on Pendulum-v1 for sweeps: 300 steps, an evaluation every 100.
const TINY: &str = "algo = \"d2q\"\nenv = \"Pendulum-v1\"\nsteps = 300\nstart_steps = 100\neval_every = 100\neval_episodes = 1\nlog_every = 100\n\n[agent]\nhidden = [16, 16]\n";

/// A design that is not a product (issue 38's ablation): a grid over lambda, lambda 2 without
/// the control variate, and TD3 beside them, as one sweep: seeds outermost, the extra points
/// after the grid's, each run labelled by its own point.
#[test]
fn a_sweep_adds_its_listed_points_to_the_grid() {
    let dir = tempfile::tempdir().unwrap();
    let points = "[sweep]\nseeds = \"0..2\"\n\n[sweep.grid]\nagent.lambda = [0, 8]\n\n[[sweep.points]]\nagent.lambda = 2\nagent.beta = \"zero\"\n\n[[sweep.points]]\nalgo = \"td3\"\n";
    fs::write(dir.path().join("ablation.toml"), format!("{TINY}\n{points}")).unwrap();
    let planned = stdout(&d2q(&["sweep", "ablation.toml", "--out", "sw", "--dry-run"], dir.path()));
    let names: Vec<&str> = planned.lines().filter_map(|l| l.split_once("  ").map(|(name, _)| name)).collect();
    assert_eq!(
        names,
        ["lambda0_seed0", "lambda8_seed0", "lambda2_betazero_seed0", "td3_seed0", "lambda0_seed1", "lambda8_seed1", "lambda2_betazero_seed1", "td3_seed1"],
        "{planned}"
    );
    let printed = stdout(&d2q(&["sweep", "ablation.toml", "--out", "sw", "--jobs", "2", "--quiet"], dir.path()));
    assert!(printed.contains("8 runs: 8 trained now, 0 already finished, 0 failed"), "{printed}");
    let config = |run: &str| -> toml::Table { toml::from_str(&fs::read_to_string(dir.path().join("sw/runs").join(run).join("config.toml")).unwrap()).unwrap() };
    assert_eq!((config("td3_seed1")["algo"].as_str(), config("td3_seed1")["seed"].as_integer()), (Some("td3"), Some(1)));
    let zero = config("lambda2_betazero_seed0");
    assert_eq!((zero["algo"].as_str(), zero["agent"]["beta"].as_str(), zero["agent"]["lambda"].as_float()), (Some("d2q"), Some("zero"), Some(2.0)));
    assert_eq!(config("lambda8_seed0")["agent"]["beta"].as_str(), Some("corr"), "a grid point keeps the base's beta");
    // One report, a row per point with its two seeds; the grid's rows name their beta, which
    // the listed point varies.
    let table = stdout(&d2q(&["report", "sw", "--csv"], dir.path()));
    let rows: Vec<(&str, &str)> = table
        .lines()
        .skip(1)
        .map(|l| {
            let fields: Vec<&str> = l.split(',').collect();
            (fields[0], fields[2])
        })
        .collect();
    assert_eq!(rows, [("lambda=0 beta=corr", "2"), ("lambda=8 beta=corr", "2"), ("lambda=2 beta=zero", "2"), ("td3", "2")], "{table}");
    // A point the grid already has is refused, naming both lines.
    fs::write(dir.path().join("twice.toml"), format!("{TINY}\n[sweep.grid]\nagent.lambda = [0, 8]\n\n[[sweep.points]]\nagent.lambda = 8\n")).unwrap();
    assert_one_line_error(
        &d2q(&["sweep", "twice.toml", "--dry-run"], dir.path()),
        &["twice.toml:16: `agent.lambda` = 8: this point is listed twice", "also at twice.toml:13: `agent.lambda` = 8"],
    );
}

#[test]
fn a_four_point_sweep_runs_and_running_it_again_trains_nothing_new() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let args = ["sweep", "tiny.toml", "--seeds", "0..2", "--grid", "agent.lambda=0,2", "--jobs", "2", "--out", "sw"];
    let printed = stdout(&d2q(&args, dir.path()));
    assert!(printed.contains("4 runs: 4 trained now, 0 already finished, 0 failed"), "{printed}");

    let sweep = dir.path().join("sw");
    let manifest: serde_json::Value = serde_json::from_str(&fs::read_to_string(sweep.join("sweep.json")).unwrap()).unwrap();
    let runs = manifest["runs"].as_array().unwrap();
    let names: Vec<&str> = runs.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["lambda0_seed0", "lambda2_seed0", "lambda0_seed1", "lambda2_seed1"], "seeds outermost");
    for run in runs {
        assert_eq!(run["status"], "finished", "{run}");
        let run_dir = sweep.join(run["run_dir"].as_str().unwrap());
        let config: toml::Table = toml::from_str(&fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
        assert_eq!(config["seed"].as_integer().map(|s| s as u64), run["seed"].as_u64());
        assert_eq!(config["threads"].as_integer(), Some(1), "one torch thread per run");
        assert_eq!(config["agent"]["lambda"].as_float(), run["point"][0]["value"].as_f64(), "the grid point reached the run");
        let eval = fs::read_to_string(run_dir.join("eval.csv")).unwrap();
        let steps: Vec<&str> = eval.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
        assert_eq!(steps, ["0", "100", "200", "300"]);
        let events = fs::read_dir(&run_dir).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_str().unwrap().starts_with("events.out.tfevents.")).count();
        assert_eq!(events, 1, "a TensorBoard event file in {}", run_dir.display());
    }

    let before = snapshot(&sweep.join("runs"));
    let printed = stdout(&d2q(&args, dir.path()));
    assert!(printed.contains("4 runs: 0 trained now, 4 already finished, 0 failed"), "{printed}");
    assert!(snapshot(&sweep.join("runs")) == before, "no run directory changed");

    // An interrupted run (its last evaluation missing) is trained again, the others are not.
    let eval = sweep.join("runs/lambda2_seed1/eval.csv");
    let text = fs::read_to_string(&eval).unwrap();
    fs::write(&eval, text.lines().take(3).map(|l| format!("{l}\n")).collect::<String>()).unwrap();
    let mut dry_run = args.to_vec();
    dry_run.push("--dry-run");
    let printed = stdout(&d2q(&dry_run, dir.path()));
    assert!(
        printed.contains("lambda2_seed1  train again from step 0: unfinished, evaluated at step 100 of 300, no checkpoint to resume from"),
        "its only checkpoint is of the end: {printed}"
    );
    // What is left, at the pace of the finished runs (their resources.csv): its 300 steps.
    assert!(printed.contains("4 runs in sw: 1 to train, 3 finished; 300 steps left, about 1 min one run at a time at its finished runs' pace ("), "{printed}");
    let printed = stdout(&d2q(&args, dir.path()));
    assert!(printed.contains("4 runs: 1 trained now, 3 already finished, 0 failed"), "{printed}");
    assert_eq!(fs::read_to_string(&eval).unwrap(), text, "the same seed trains to the same curve");

    // A run stopped part-way (its interrupt checkpoint at 150) resumes from it, to the same curve.
    let run_dir = sweep.join("runs/lambda0_seed0");
    let finished = fs::read_to_string(run_dir.join("eval.csv")).unwrap();
    d2q_cli::link_plugins();
    let config = config::load(Some(&sweep.join("configs/lambda0_seed0.toml")), &[]).unwrap();
    let options = TrainOptions { force: true, stop_after: Some(150), ..TrainOptions::default() };
    let err = trainer::train(&config, &run_dir, &options).unwrap_err();
    assert!(err.to_string().starts_with("interrupted after step 150"), "{err}");
    let printed = stdout(&d2q(&["sweep", "tiny.toml", "--seeds", "0..2", "--grid", "agent.lambda=0,2", "--out", "sw", "--dry-run"], dir.path()));
    assert!(printed.contains("lambda0_seed0  resume: unfinished, evaluated at step 100 of 300, newest checkpoint at step 150"), "{printed}");
    assert!(printed.contains("1 to train, 3 finished; 150 steps left, about 1 min"), "from its checkpoint: {printed}");
    // While processes write the run and the sweep directory, the dry run says so and takes
    // nothing from them (a real sweep would find both locks held).
    {
        let _run = DirLock::acquire(&run_dir, "run directory").unwrap();
        let _sweep = DirLock::acquire(&sweep, "sweep directory").unwrap();
        let printed = stdout(&d2q(&["sweep", "tiny.toml", "--seeds", "0..2", "--grid", "agent.lambda=0,2", "--out", "sw", "--dry-run"], dir.path()));
        let holder = format!("(d2q pid {} on ", std::process::id());
        assert!(printed.starts_with(&format!("a sweep is writing sw now {holder}")), "{printed}");
        assert!(printed.contains(&format!("lambda0_seed0  training now {holder}")), "{printed}");
        assert!(printed.contains("): evaluated at step 100 of 300, newest checkpoint at step 150; "), "{printed}");
        assert!(printed.contains(" steps/s lately, about 1 min left\n"), "its pace, from its resources.csv: {printed}");
        assert!(printed.contains("lambda2_seed0  skip (finished)\n"), "{printed}");
    }
    let printed = stdout(&d2q(&args, dir.path()));
    assert!(printed.contains("4 runs: 1 trained now, 3 already finished, 0 failed"), "{printed}");
    assert_eq!(fs::read_to_string(run_dir.join("eval.csv")).unwrap(), finished, "resumed to the same curve");
    let log = fs::read_to_string(sweep.join("logs/lambda0_seed0.log")).unwrap();
    assert!(log.contains("resuming ") && log.contains("at step 150 of 300"), "{log}");

    // The sweep reads back as a table with one row per lambda, and plots with an ablation.
    let table = stdout(&d2q(&["report", "sw", "--csv"], dir.path()));
    let labels: Vec<&str> = table.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(labels, ["lambda=0", "lambda=2"], "{table}");
    assert!(table.lines().skip(1).all(|l| l.split(',').nth(2) == Some("2")), "two seeds per cell: {table}");
    let printed = stdout(&d2q(&["plot", "sw"], dir.path()));
    for file in ["learning-curves.png", "learning-curves.svg", "learning-curves-lambda.png", "learning-curves-lambda.svg"] {
        assert!(printed.contains(file) && sweep.join(file).is_file(), "{file}: {printed}");
    }
    let (_, _, colours, has_blue) = png_facts(&sweep.join("learning-curves-lambda.png"), [31, 119, 180]);
    assert!(colours > 20 && has_blue, "an ablation line is drawn ({colours} colours)");

    // The same directory with another grid is refused before anything changes.
    let before = snapshot(&sweep.join("runs"));
    let out = d2q(&["sweep", "tiny.toml", "--seeds", "0..2", "--grid", "agent.lambda=0,4", "--out", "sw"], dir.path());
    assert_one_line_error(&out, &["sweep directory sw", "lambda2_seed0", "does not plan", "another --out"]);
    let out = d2q(&["sweep", "tiny.toml", "--seeds", "0..2", "--grid", "agent.lambda=0,2", "--set", "agent.lr=0.01", "--out", "sw"], dir.path());
    assert_one_line_error(&out, &["run `lambda0_seed0`", "different config", "`agent.lr` (0.001 vs 0.01"]);
    assert!(snapshot(&sweep.join("runs")) == before, "nothing changed");
}

#[test]
fn the_paper_sweep_file_plans_seven_tasks_four_algorithms_five_seeds() {
    let dir = tempfile::tempdir().unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-table1.toml");
    let out = d2q(&["sweep", config, "--dry-run"], dir.path());
    let printed = stdout(&out);
    assert!(printed.contains("140 runs in sweeps/paper-table1: 140 to train, 0 finished"), "{printed}");
    // Gymnasium's half_cheetah.xml uses a deprecated attribute, which is not the user's to fix.
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("warning: MuJoCo"), "{stderr}");
    for run in ["d2q_HalfCheetah-v5_seed0", "td3_Walker2d-v5_seed4", "ddpg_InvertedDoublePendulum-v5_seed2", "d2q_Reacher-v5_seed1", "sac_Ant-v5_seed3"] {
        assert!(printed.lines().any(|l| l.starts_with(&format!("{run}  train"))), "{run} in:\n{printed}");
    }
    // Not even libmujoco's MUJOCO_LOG.TXT: its warnings go to stderr.
    let written: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(written.is_empty(), "a dry run writes nothing: {written:?}");
}

#[test]
fn a_deprecation_in_the_users_own_model_file_is_shown() {
    let dir = tempfile::tempdir().unwrap();
    let assets = d2q_envs::venv::gymnasium_mujoco_assets().unwrap();
    fs::copy(assets.join("half_cheetah.xml"), dir.path().join("cheetah.xml")).unwrap();
    fs::write(dir.path().join("own.toml"), "env = \"HalfCheetah-v5\"\n\n[env_options]\nxml_file = \"./cheetah.xml\"\n").unwrap();
    let out = d2q(&["sweep", "own.toml", "--dry-run"], dir.path());
    assert!(stdout(&out).contains("1 to train"), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("warning: MuJoCo: compiler attribute 'settotalmass' is deprecated"), "{stderr}");
}

/// Every sweep file in configs/ and configs/results/ plans its runs (a dry run: nothing trains).
#[test]
fn every_shipped_sweep_file_plans() {
    let dir = tempfile::tempdir().unwrap();
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut files: Vec<PathBuf> = Vec::new();
    for folder in [configs.clone(), configs.join("results")] {
        files.extend(fs::read_dir(folder).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "toml")));
    }
    let sweeps: Vec<PathBuf> = files.into_iter().filter(|f| fs::read_to_string(f).unwrap().contains("[sweep]")).collect();
    assert!(sweeps.len() >= 5, "{sweeps:?}");
    for file in sweeps {
        let printed = stdout(&d2q(&["sweep", file.to_str().unwrap(), "--dry-run", "--out", "planned"], dir.path()));
        assert!(printed.contains(" to train, 0 finished"), "{}: {printed}", file.display());
    }
}

// --- bad input ---------------------------------------------------------------------------------

#[test]
fn sweep_grid_key_that_is_not_a_config_field() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let out = d2q(&["sweep", "tiny.toml", "--grid", "agent.lamda=0,1"], dir.path());
    assert_one_line_error(&out, &["--grid agent.lamda=0", "unknown field `lamda`", "lambda"]);
    let out = d2q(&["sweep", "tiny.toml", "--grid", "stepz=1,2"], dir.path());
    assert_one_line_error(&out, &["--grid stepz=1", "unknown field `stepz`"]);
    assert!(!dir.path().join("sweeps").exists(), "nothing written");
}

#[test]
fn sweep_grid_value_of_the_wrong_type_fails_before_any_run() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    // The first value is fine: the bad second one must still stop the sweep before it starts.
    let out = d2q(&["sweep", "tiny.toml", "--grid", "agent.lambda=0,fast"], dir.path());
    assert_one_line_error(&out, &["--grid agent.lambda=fast", "expected a number"]);
    let out = d2q(&["sweep", "tiny.toml", "--grid", "agent.beta=corr,2"], dir.path());
    assert_one_line_error(&out, &["--grid agent.beta=2", "[0, 1]"]);
    let out = d2q(&["sweep", "tiny.toml", "--seeds", "5..2"], dir.path());
    assert_one_line_error(&out, &["--seeds 5..2", "empty"]);
    let out = d2q(&["sweep", "tiny.toml", "--jobs", "0"], dir.path());
    assert_one_line_error(&out, &["--jobs 0"]);
    assert!(!dir.path().join("sweeps").exists(), "nothing written");
}

#[test]
fn sweep_file_errors_name_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let text = format!("{TINY}\n[sweep]\nseeds = [0, 1]\n\n[sweep.grid]\nagent.lambda = [0, 1]\nagent.beta = [\"corr\", \"sometimes\"]\n");
    fs::write(dir.path().join("s.toml"), text).unwrap();
    let out = d2q(&["sweep", "s.toml"], dir.path());
    assert_one_line_error(&out, &["s.toml:17: `agent.beta` = sometimes", "unknown beta `sometimes`"]);
    fs::write(dir.path().join("t.toml"), TINY.replace("hidden", "hiden")).unwrap();
    let out = d2q(&["sweep", "t.toml", "--grid", "agent.lambda=0,1"], dir.path());
    assert_one_line_error(&out, &["t.toml:10: `agent.hiden`", "unknown field `hiden`"]);
    assert!(!dir.path().join("sweeps").exists(), "nothing written");
}

#[test]
fn report_and_plot_refuse_an_empty_run_directory_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    fs::create_dir(dir.path().join("empty")).unwrap();
    let out = d2q(&["report", "empty", "--out", "table"], dir.path());
    assert_one_line_error(&out, &["empty is empty", "config.toml and eval.csv", "sweep.json"]);
    let out = d2q(&["plot", "empty", "--out", "curves"], dir.path());
    assert_one_line_error(&out, &["empty is empty"]);
    let out = d2q(&["report", "missing"], dir.path());
    assert_one_line_error(&out, &["missing does not exist"]);
    fs::create_dir_all(dir.path().join("junk/notes")).unwrap();
    let out = d2q(&["report", "junk"], dir.path());
    assert_one_line_error(&out, &["junk holds no runs"]);
    let names: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 2, "no output files: {names:?}");
}

/// A sweep directory as `d2q sweep` leaves it: a grid over `agent.lambda` (0, 1) and
/// `agent.beta` ("a", "b") of D2Q on Hopper-v5, seeds 0 to 2, flat curves at
/// 100 + 10 lambda + 1000 [beta = b] + seed.
fn synthetic_grid_sweep(dir: &Path) {
    let mut runs = Vec::new();
    for seed in 0..3u64 {
        for lambda in [0, 1] {
            for beta in ["a", "b"] {
                let name = format!("lambda{lambda}_beta{beta}_seed{seed}");
                let level = 100.0 + 10.0 * f64::from(lambda) + if beta == "b" { 1000.0 } else { 0.0 } + seed as f64;
                let agent = format!("[agent]\nlambda = {lambda}\nbeta = \"{beta}\"\n");
                synthetic_run(&dir.join("runs").join(&name), "d2q", "Hopper-v5", seed, &[level; 12], &agent);
                runs.push(format!(
                    r#"{{"name":"{name}","point":[{{"key":"agent.lambda","value":{lambda}}},{{"key":"agent.beta","value":"{beta}"}}],"seed":{seed},"run_dir":"runs/{name}","config":"runs/{name}/config.toml","status":"finished"}}"#
                ));
            }
        }
    }
    let grid = r#"[{"key":"agent.lambda","values":[0,1]},{"key":"agent.beta","values":["a","b"]}]"#;
    let manifest = format!(r#"{{"format":1,"config":"grid.toml","grid":{grid},"seeds":[0,1,2],"runs":[{}]}}"#, runs.join(","));
    fs::write(dir.join("sweep.json"), manifest).unwrap();
}

#[test]
fn report_compares_rows_with_a_baseline_and_pools_grid_points_with_by() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = dir.path().join("sw");
    synthetic_grid_sweep(&sweep);
    let report = |extra: &[&str]| {
        let mut args = vec!["report", "sw", "--bootstrap-reps", "2000"];
        args.extend(extra);
        d2q(&args, dir.path())
    };

    // One row per grid point. `lambda=1 beta=a` scores {110, 111, 112} against the baseline's
    // {100, 101, 102}: +10, and of the C(6, 3) = 20 splits only the observed one and its mirror
    // are 10 apart (p = 0.1, exact); every run beats every baseline run (PoI 1). `lambda=0
    // beta=b` sits 1000 above, `lambda=1 beta=b` 1010. Holm's adjustment over the three
    // comparisons: 3 x 0.1 for the smallest, then raised to it for the two others.
    let markdown = stdout(&report(&["--baseline", "lambda=0 beta=a"]));
    let section = &markdown[markdown.find("## Against lambda=0 beta=a").expect(&markdown)..];
    assert!(section.contains("| lambda=1 beta=a | +10.00 (p=0.100, Holm 0.300, PoI 1.00) |"), "{section}");
    assert!(section.contains("| lambda=0 beta=b | +1000.00 (p=0.100, Holm 0.300, PoI 1.00) |"), "{section}");
    assert!(!section.contains("| lambda=0 beta=a |"), "no row for the baseline itself: {section}");
    let csv = stdout(&report(&["--baseline", "lambda=0 beta=a", "--csv"]));
    assert!(csv.lines().next().unwrap().ends_with(",failures,baseline,difference,p_value,p_exact,probability_of_improvement,p_holm"), "{csv}");
    assert!(
        csv.lines().any(|l| l.starts_with("lambda=1 beta=a,Hopper-v5,3,")
            && l.contains(",lambda=0 beta=a,10,0.1,true,1,")
            && l.rsplit(',').next().unwrap().parse::<f64>().is_ok_and(|p| (p - 0.3).abs() < 1e-12)),
        "{csv}"
    );
    assert!(csv.lines().any(|l| l.starts_with("lambda=0 beta=a,Hopper-v5,3,") && l.ends_with(",lambda=0 beta=a,,,,,")), "{csv}");

    // --by lambda pools the beta points: two rows of 6 runs, 601 and 611 on average. The labels
    // are exchanged only within a beta: each stratum's 20 subsets reach the observed +10 (or
    // its mirror) only at its extremes, so 2 of the 400 relabellings do (p = 0.005, counted
    // exactly). Pooled without strata, the beta's 1000 would drown the difference.
    let markdown = stdout(&report(&["--by", "lambda", "--baseline", "lambda=0"]));
    assert!(markdown.contains("| lambda=0 | 601.00 ± 500.00 |") && markdown.contains("| lambda=1 | **611.00 ± 500.00** |"), "{markdown}");
    assert!(markdown.contains("| lambda=1 | +10.00 (p=0.005, PoI 1.00) |"), "{markdown}");
    assert!(markdown.contains("mean ± std over 6 runs (`--by`"), "{markdown}");
    // The grid key's full name works as well, and so does pooling the other key.
    assert_eq!(stdout(&report(&["--by", "agent.lambda", "--baseline", "lambda=0"])), markdown);
    // A key named twice (in both forms) labels the row once.
    assert_eq!(stdout(&report(&["--by", "lambda", "--by", "agent.lambda", "--baseline", "lambda=0"])), markdown);
    let by_beta = stdout(&report(&["--by", "beta", "--baseline", "beta=a"]));
    assert!(by_beta.contains("| beta=b | +1000.00 (p=0.005, PoI 1.00) |"), "the same design with lambda as the strata: {by_beta}");
    // Both keys in `--by` give the grid points back, labelled in the order `--by` names them.
    let both = stdout(&report(&["--by", "beta", "--by", "lambda", "--baseline", "beta=a lambda=0"]));
    assert!(both.contains("| beta=a lambda=1 | +10.00 (p=0.100, Holm 0.300, PoI 1.00) |"), "{both}");

    // The p-values match benches/permutation_test.py, the reference the results pages used.
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../benches/permutation_test.py");
    let python = d2q_envs::venv::venv_dir().map(|v| v.join("bin/python")).filter(|p| p.exists()).unwrap_or_else(|| "python3".into());
    let reference = std::process::Command::new(python)
        .args([script, &format!("{}/runs/lambda1_betaa_seed*", sweep.display()), &format!("{}/runs/lambda0_betaa_seed*", sweep.display())])
        .output()
        .expect("python runs");
    let reference = String::from_utf8_lossy(&reference.stdout);
    assert!(reference.contains("max average return: 111 ± 1 (n=3) against 101 ± 1 (n=3): difference +10, two-sided p = 0.1"), "{reference}");

    // Bad input: one line, nothing written. A pooled row still averages one config but for the
    // pooled keys: a run that also differs in a key outside the grid is refused.
    let odd = sweep.join("runs/lambda0_betab_seed2/config.toml");
    let config = fs::read_to_string(&odd).unwrap();
    fs::write(&odd, config.replace("[agent]\n", "[agent]\nlr = 0.01\n")).unwrap();
    assert_one_line_error(&report(&["--by", "lambda"]), &["both `lambda=0` on Hopper-v5 but differ in `agent.lr`"]);
    fs::write(&odd, config).unwrap();
    assert_one_line_error(&report(&["--baseline", "lambda=2"]), &["--baseline lambda=2", "no row has that label", "`lambda=0 beta=a`"]);
    assert_one_line_error(&report(&["--by", "env"]), &["--by env", "columns"]);
    assert_one_line_error(&report(&["--by", "gamma"]), &["--by gamma", "no grid value", "agent.lambda, agent.beta"]);
}

/// A sweep directory of TD3 on Hopper-v5 over one grid key, seeds 0 to 2: `agent` is the config's
/// fixed `[agent]` table, and point `i`'s curves are flat at `levels[i]` + seed.
fn one_key_sweep(dir: &Path, key: &str, values: &[&str], agent: &str, levels: &[f64]) {
    let short = key.strip_prefix("agent.").unwrap();
    let mut runs = Vec::new();
    for seed in 0..3u64 {
        for (value, level) in values.iter().zip(levels) {
            let name = format!("{short}{value}_seed{seed}");
            let agent = format!("[agent]\n{agent}{short} = \"{value}\"\n");
            synthetic_run(&dir.join("runs").join(&name), "td3", "Hopper-v5", seed, &[level + seed as f64; 12], &agent);
            runs.push(format!(
                r#"{{"name":"{name}","point":[{{"key":"{key}","value":"{value}"}}],"seed":{seed},"run_dir":"runs/{name}","config":"runs/{name}/config.toml","status":"finished"}}"#
            ));
        }
    }
    let values = values.iter().map(|v| format!("\"{v}\"")).collect::<Vec<_>>().join(",");
    let manifest = format!(r#"{{"format":1,"config":"c.toml","grid":[{{"key":"{key}","values":[{values}]}}],"seeds":[0,1,2],"runs":[{}]}}"#, runs.join(","));
    fs::write(dir.join("sweep.json"), manifest).unwrap();
}

#[test]
fn report_labels_name_what_a_sweep_fixed_outside_its_grid_where_cells_differ_in_it() {
    let dir = tempfile::tempdir().unwrap();
    // Issue 20's layout: one sweep over `precision`, another over `target_precision` with
    // `precision = "bf16"` fixed in its config.
    one_key_sweep(&dir.path().join("plain"), "agent.precision", &["f32", "bf16"], "", &[100.0, 80.0]);
    one_key_sweep(&dir.path().join("targets"), "agent.target_precision", &["f32"], "precision = \"bf16\"\n", &[90.0]);
    let report = |dirs: &[&str]| {
        let mut args = vec!["report"];
        args.extend(dirs);
        args.extend(["--baseline", "precision=f32", "--bootstrap-reps", "2000"]);
        stdout(&d2q(&args, dir.path()))
    };
    let both = report(&["plain", "targets"]);
    // {90, 91, 92} against {100, 101, 102}.
    assert!(both.contains("| target_precision=f32 precision=bf16 | -10.00 (p=0.100"), "{both}");
    assert!(both.contains("| precision=bf16 | -20.00 (p=0.100"), "the plain cells keep their labels: {both}");
    assert!(!both.lines().any(|l| l.starts_with("| target_precision=f32 |")), "{both}");
    // Alone, a sweep's cells differ only in their grid keys, and so do their labels.
    let alone = report(&["plain"]);
    assert!(alone.contains("| precision=bf16 | -20.00 (p=0.100"), "{alone}");
    let targets = stdout(&d2q(&["report", "targets"], dir.path()));
    assert!(targets.contains("| target_precision=f32 |"), "{targets}");
}

/// Two sweeps with the same grid point, one of them fixing another value outside its grid (issue
/// 38's layout: lambda in {0, 2} at beta "corr", and lambda 2 with beta "zero"), read as one
/// folder: the cells that share `lambda=2` are told apart by that value instead of refused.
#[test]
fn report_tells_apart_two_sweeps_cells_of_one_grid_point_by_what_they_fixed() {
    let dir = tempfile::tempdir().unwrap();
    one_key_sweep(&dir.path().join("studies/corr"), "agent.lambda", &["0", "2"], "beta = \"corr\"\n", &[100.0, 110.0]);
    one_key_sweep(&dir.path().join("studies/zero"), "agent.lambda", &["2"], "beta = \"zero\"\n", &[130.0]);
    let out = stdout(&d2q(&["report", "studies", "--baseline", "lambda=2 beta=corr", "--bootstrap-reps", "2000"], dir.path()));
    // {130, 131, 132} against {110, 111, 112}; {100, 101, 102} against them.
    assert!(out.contains("| lambda=2 beta=zero | +20.00 (p=0.100"), "{out}");
    assert!(out.contains("| lambda=0 beta=corr | -10.00 (p=0.100"), "{out}");
    assert!(!out.lines().any(|l| l.starts_with("| lambda=2 |")), "{out}");
    // Alone, each sweep's labels are its grid points.
    let zero = stdout(&d2q(&["report", "studies/zero"], dir.path()));
    assert!(zero.contains("| lambda=2 |"), "{zero}");
    // `--by beta` reads beta from the configs (no sweep's grid has it) and pools lambda in the
    // beta=corr row; lambda and beta together give the four cells back.
    let by_beta = stdout(&d2q(&["report", "studies", "--by", "beta", "--baseline", "beta=corr"], dir.path()));
    assert!(by_beta.contains("mean ± std over 6 runs (`--by`"), "{by_beta}");
    assert!(by_beta.lines().any(|l| l.starts_with("| beta=zero |")), "{by_beta}");
    // The rows share only the lambda=2 stratum, and only it is compared: {130, 131, 132} against
    // {110, 111, 112}, not against beta=corr's mean over lambda 0 and 2 (106, which gives +25).
    assert!(by_beta.contains("| beta=zero | +20.00 (p=0.100"), "{by_beta}");
    // `--where lambda=2` keeps that stratum alone, so the rows are the means the test compares.
    let within = stdout(&d2q(&["report", "studies", "--by", "beta", "--where", "lambda=2", "--baseline", "beta=corr"], dir.path()));
    assert!(within.contains("mean ± std over 3 runs") && within.contains("\n`--where lambda=2` left out 3 runs: "), "{within}");
    assert!(within.contains("| beta=corr | 111.00 ± 0.82 |") && within.contains("| beta=zero | **131.00 ± 0.82** |"), "not 106 pooled: {within}");
    let metric = stdout(&d2q(&["report", "studies", "--where", "lambda=2", "--where", "beta=zero", "--metric", "return_mean"], dir.path()));
    assert!(metric.ends_with("\n`--where lambda=2 --where beta=zero` left out 6 runs: the tables hold the runs whose config has those values.\n"), "{metric}");
    assert_one_line_error(&d2q(&["report", "studies", "--where", "lambda"], dir.path()), &["--where lambda: give KEY=VALUE"]);
    assert_one_line_error(
        &d2q(&["plot", "studies", "--where", "lambda=5", "--out", "fig"], dir.path()),
        &["--where lambda=5 keeps none of the 9 runs under studies (the runs left out have lambda 0, 2)"],
    );
    assert!(!dir.path().join("fig.png").exists());
    let both =
        stdout(&d2q(&["report", "studies", "--by", "lambda", "--by", "beta", "--baseline", "lambda=2 beta=corr", "--bootstrap-reps", "2000"], dir.path()));
    assert!(both.contains("| lambda=2 beta=zero | +20.00 (p=0.100"), "{both}");
    // `--by lambda` alone would pool two betas into one row: refused, naming the key.
    assert_one_line_error(&d2q(&["report", "studies", "--by", "lambda"], dir.path()), &["both `lambda=2` on Hopper-v5 but differ in `agent.beta`"]);
    // Two cells of one label that nothing outside the grid tells apart (a key one of them does
    // not set) are still one cell of two configs: refused.
    one_key_sweep(&dir.path().join("other"), "agent.lambda", &["2"], "lr = 0.01\n", &[130.0]);
    assert_one_line_error(
        &d2q(&["report", "studies/corr", "other"], dir.path()),
        &["both `lambda=2` on Hopper-v5 but differ in `agent.beta` (\"corr\" vs unset)", "a cell averages seeds of one config"],
    );
}

#[test]
fn report_refuses_runs_that_do_not_belong_in_one_table_and_keeps_the_old_report() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let curve = [1.0, 2.0, 3.0];
    let a = synthetic_run(&root.join("a"), "d2q", "Hopper-v5", 0, &curve, "");
    fs::write(root.join("table.md"), "the old report").unwrap();
    let report = |dirs: &[&Path]| {
        let mut args = vec!["report".to_owned()];
        args.extend(dirs.iter().map(|d| d.to_str().unwrap().to_owned()));
        args.extend(["--out".into(), "table.md".into()]);
        d2q(&args.iter().map(String::as_str).collect::<Vec<_>>(), root)
    };

    // Another env's protocol in the same column: a run that trained for fewer steps.
    let short = synthetic_run(&root.join("short"), "td3", "Hopper-v5", 0, &curve[..2], "");
    assert_one_line_error(&report(&[&a, &short]), &["same Hopper-v5 column", "`steps` (10 vs 5)", "not comparable"]);
    // The same env with other env options is another env.
    let heavy = synthetic_run(&root.join("heavy"), "td3", "Hopper-v5", 0, &curve, "[env_options]\nforward_reward_weight = 2.0\n");
    assert_one_line_error(&report(&[&a, &heavy]), &["same Hopper-v5 column", "`env_options.forward_reward_weight` (unset vs 2.0)"]);
    // Two seeds of one cell that differ in a hyperparameter.
    let other_lambda = synthetic_run(&root.join("lambda4"), "d2q", "Hopper-v5", 1, &curve, "[agent]\nlambda = 4.0\n");
    assert_one_line_error(&report(&[&a, &other_lambda]), &["both `d2q` on Hopper-v5", "`agent.lambda` (unset vs 4.0)"]);
    // Or in the precision of their products (issue 20: `precision = "auto"` records the one used).
    let bf16 = synthetic_run(&root.join("bf16"), "d2q", "Hopper-v5", 1, &curve, "[agent]\nprecision = \"bf16\"\n");
    assert_one_line_error(&report(&[&a, &bf16]), &["both `d2q` on Hopper-v5", "`agent.precision` (unset vs \"bf16\")"]);
    // The same seed twice.
    let twin = synthetic_run(&root.join("twin"), "d2q", "Hopper-v5", 0, &curve, "");
    assert_one_line_error(&report(&[&a, &twin]), &["both seed 0 of `d2q` on Hopper-v5"]);
    // An unfinished run, and eval.csv that does not match its config.
    let unfinished = synthetic_run(&root.join("unfinished"), "d2q", "Hopper-v5", 1, &curve, "");
    fs::write(unfinished.join("config.toml"), "algo = \"d2q\"\nenv = \"Hopper-v5\"\nsteps = 20\nseed = 1\neval_every = 5\n").unwrap();
    assert_one_line_error(&report(&[&a, &unfinished]), &["unfinished", "up to step 10 of 20", "running the same d2q sweep again", "--unfinished skip"]);
    {
        // While a process trains it, the error says to wait for that process.
        let _training = DirLock::acquire(&unfinished, "run directory").unwrap();
        let holder = format!("d2q pid {} on ", std::process::id());
        assert_one_line_error(&report(&[&a, &unfinished]), &["up to step 10 of 20", &holder, "is training it now: wait for it", "--unfinished skip"]);
    }
    let garbled = synthetic_run(&root.join("garbled"), "d2q", "Hopper-v5", 1, &curve, "");
    fs::write(garbled.join("eval.csv"), "step,return_mean,return_std,length_mean\n0,1,0,1\n7,2,0,1\n").unwrap();
    assert_one_line_error(&report(&[&a, &garbled]), &["eval.csv: row 3 is step 7", "different runs"]);
    assert_eq!(fs::read_to_string(root.join("table.md")).unwrap(), "the old report", "nothing overwritten");
    assert!(!root.join("table.csv").exists(), "no partial output");

    // Skipping the unfinished run gives a table of the rest.
    let out = d2q(&["report", a.to_str().unwrap(), unfinished.to_str().unwrap(), "--unfinished", "skip"], root);
    assert!(stdout(&out).contains("1 unfinished run was left out"));
}

/// Does what a Ctrl-C in the terminal does to a running sweep, SIGINT to it (its runs have their
/// own group), and returns its stderr once it has exited, as an interrupted sweep does, with 1.
fn interrupt_sweep(sweep: std::process::Child) -> String {
    assert!(std::process::Command::new("kill").arg("-INT").arg(sweep.id().to_string()).status().unwrap().success());
    let out = sweep.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    stderr
}

#[test]
fn an_interrupted_sweep_stops_its_runs_with_checkpoints_and_resumes_them() {
    let dir = tempfile::tempdir().unwrap();
    let long = TINY.replace("steps = 300", "steps = 4000").replace("eval_every = 100", "eval_every = 1000") + "\n";
    let long = long.replace("log_every = 100\n", "log_every = 100\ncheckpoint_every = 500\n");
    fs::write(dir.path().join("long.toml"), long).unwrap();
    let args = ["sweep", "long.toml", "--seeds", "0..2", "--jobs", "1", "--out", "sw", "--quiet"];
    let mut sweep = spawn_d2q(&args, dir.path());
    let first = dir.path().join("sw/runs/seed0");
    wait_for_checkpoint(&first, 500, &mut sweep);
    let stderr = interrupt_sweep(sweep);
    assert!(stderr.contains("stopped seed0 with a checkpoint; it resumes when the sweep runs again"), "{stderr}");
    let last = stderr.lines().last().unwrap_or_default();
    assert_eq!(last, "error: sweep sw interrupted: 0 runs trained now, 2 left; run the same command again to resume them");
    let log = fs::read_to_string(dir.path().join("sw/logs/seed0.log")).unwrap();
    assert!(log.contains("interrupted after step ") && log.contains("continue with: d2q train --resume"), "{log}");
    assert!(!dir.path().join("sw/runs/seed1").exists(), "no new run started after the interruption");

    let again = d2q(&args, dir.path());
    let (printed, said) = (stdout(&again), String::from_utf8_lossy(&again.stderr).into_owned());
    assert!(printed.contains("2 runs: 2 trained now, 0 already finished, 0 failed"), "{printed}");
    assert!(said.contains("seed0: unfinished; it resumes from its newest checkpoint"), "{said}");
    let log = fs::read_to_string(dir.path().join("sw/logs/seed0.log")).unwrap();
    assert!(log.contains("resuming "), "the first run resumed: {log}");
    let eval = fs::read_to_string(first.join("eval.csv")).unwrap();
    assert_eq!(eval.lines().count(), 6, "header and steps 0, 1000, ..., 4000 once each: {eval}");
}

#[test]
fn an_interrupted_sweep_of_an_agent_that_cannot_resume_trains_its_run_again() {
    let dir = tempfile::tempdir().unwrap();
    let long =
        TINY.replace("algo = \"d2q\"", "algo = \"td3-autograd\"").replace("steps = 300", "steps = 4000").replace("eval_every = 100", "eval_every = 1000");
    fs::write(dir.path().join("long.toml"), long.replace("log_every = 100\n", "log_every = 100\ncheckpoint_every = 500\n")).unwrap();
    let args = ["sweep", "long.toml", "--seeds", "0..1", "--jobs", "1", "--out", "sw", "--quiet"];
    let mut sweep = spawn_d2q(&args, dir.path());
    let run = dir.path().join("sw/runs/seed0");
    // Past the scheduled checkpoint at 500: the evaluation at step 1000 is written.
    let evaluated = || fs::read_to_string(run.join("eval.csv")).is_ok_and(|e| e.lines().count() >= 3).then_some(());
    wait_until(&mut sweep, "the evaluation at step 1000", 300, evaluated);
    let stderr = interrupt_sweep(sweep);
    assert!(stderr.contains("stopped seed0 without a checkpoint (its agent cannot resume); it trains again from the start"), "{stderr}");
    assert_eq!(fs::read_dir(run.join("checkpoints")).map_or(0, |files| files.count()), 0, "no checkpoint written");

    let again = d2q(&args, dir.path());
    let (printed, said) = (stdout(&again), String::from_utf8_lossy(&again.stderr).into_owned());
    assert!(printed.contains("sweep sw: 1 run: 1 trained now, 0 already finished, 0 failed"), "{printed}");
    assert!(
        said.contains("seed0: unfinished, with no checkpoint to resume from (none was written, or this machine did not keep it); it trains again from step 0"),
        "{said}"
    );
    let log = fs::read_to_string(dir.path().join("sw/logs/seed0.log")).unwrap();
    assert!(log.contains("writes no checkpoints") && !log.contains("resuming "), "trained from the start: {log}");
    let eval = fs::read_to_string(run.join("eval.csv")).unwrap();
    assert_eq!(eval.lines().count(), 6, "header and steps 0, 1000, ..., 4000 once each: {eval}");
}

/// A run directory with a train metric (`corr`) in `metrics.jsonl` and the bias columns in
/// `eval.csv`: `corr` ends at `corr_end`, `bias_mean` is `bias` throughout.
fn run_with_metrics(dir: &Path, algo: &str, seed: u64, bias: f64, corr_end: f64) -> PathBuf {
    let returns = [0.0, 1.0, 2.0];
    synthetic_run(dir, algo, "Hopper-v5", seed, &returns, "");
    let rows: String = (0..3).map(|i| format!("{},{},0,1,10,{bias},0.5,0.1\n", 5 * i, returns[i])).collect();
    fs::write(dir.join("eval.csv"), format!("step,return_mean,return_std,length_mean,bias_states,bias_mean,bias_std,bias_normalized\n{rows}")).unwrap();
    let metrics = format!("{{\"kind\":\"train\",\"step\":5,\"corr\":0.5}}\n{{\"kind\":\"train\",\"step\":10,\"corr\":{corr_end}}}\n");
    fs::write(dir.join("metrics.jsonl"), metrics).unwrap();
    dir.to_owned()
}

#[test]
fn report_and_plot_take_any_logged_metric_and_name_the_logged_ones_for_an_unknown_key() {
    let root = tempfile::tempdir().unwrap();
    for (seed, (bias, corr)) in [(1.0, 0.1), (3.0, 0.3)].into_iter().enumerate() {
        run_with_metrics(&root.path().join(format!("d2q-{seed}")), "d2q", seed as u64, bias, corr);
    }
    run_with_metrics(&root.path().join("td3-0"), "td3", 0, -2.0, 0.0);
    let dir = root.path().to_str().unwrap();

    // bias_mean: the mean of the last 2 values, then over the runs: d2q (1 + 3) / 2 = 2 ± 1.
    let out = stdout(&d2q(&["report", dir, "--metric", "bias_mean", "--window", "2", "--bootstrap-reps", "100"], root.path()));
    assert!(out.contains("## `bias_mean` at the end") && out.contains("## `bias_mean` over training"), "{out}");
    assert!(out.contains("| d2q | 2.000 ± 1.000 [1.000, 3.000] (n=2) |"), "{out}");
    assert!(out.contains("| td3 | -2.000 ± 0 [no interval: one run] (n=1) |"), "{out}");
    // corr, a train metric: at the end (window 1) d2q 0.2 ± 0.1; over training (0.5 + 0.1) / 2 and (0.5 + 0.3) / 2.
    let out = stdout(&d2q(&["report", dir, "--metric", "corr", "--window", "1", "--bootstrap-reps", "100", "--csv"], root.path()));
    assert!(out.starts_with("metric,label,env,runs,end_mean,"), "{out}");
    let d2q_row = out.lines().find(|l| l.starts_with("corr,d2q,")).unwrap();
    let fields: Vec<f64> = d2q_row.split(',').skip(3).map(|f| f.parse().unwrap()).collect();
    let close = |got: f64, want: f64| assert!((got - want).abs() < 1e-12, "{got} vs {want} in {d2q_row}");
    close(fields[0], 2.0);
    close(fields[1], 0.2);
    close(fields[2], 0.1);
    close(fields[5], 0.35);
    // Against a baseline: d2q's end bias minus td3's.
    let out = stdout(&d2q(&["report", dir, "--metric", "bias_mean", "--baseline", "td3", "--bootstrap-reps", "100"], root.path()));
    assert!(out.contains("| d2q | +4.000 (p="), "{out}");
    assert!(!out.contains("Holm"), "one comparison has nothing to adjust over: {out}");
    // Several metrics: one report, their sections in the order given, a key given twice once,
    // each with the numbers it has alone; the CSV's rows name their metric.
    let args = ["report", dir, "--metric", "corr", "--metric", "bias_mean", "--metric", "corr", "--window", "2", "--bootstrap-reps", "100"];
    let out = stdout(&d2q(&args, root.path()));
    let (corr_at, bias_at) = (out.find("## `corr` at the end").unwrap(), out.find("## `bias_mean` at the end").unwrap());
    assert!(corr_at < bias_at && out.matches("## `corr` at the end").count() == 1, "{out}");
    assert!(out[bias_at..].contains("| d2q | 2.000 ± 1.000 [1.000, 3.000] (n=2) |"), "{out}");
    let csv = stdout(&d2q(&[&args[..], &["--csv"]].concat(), root.path()));
    let metrics: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(metrics, ["corr", "corr", "bias_mean", "bias_mean"], "{csv}");
    // Every run's own values: corr ends at 0.1 and 0.3 for d2q's seeds, 0 for td3's; over
    // training (0.5 + end) / 2. The CSV then has a row per run.
    let args = ["report", dir, "--metric", "corr", "--window", "1", "--seeds", "--bootstrap-reps", "100"];
    let out = stdout(&d2q(&args, root.path()));
    for row in ["| d2q seed 0 | 0.1000 / 0.3000 |", "| d2q seed 1 | 0.3000 / 0.4000 |", "| td3 seed 0 | 0 / 0.2500 |"] {
        assert!(out.contains(row), "{row} in {out}");
    }
    let csv = stdout(&d2q(&[&args[..], &["--csv"]].concat(), root.path()));
    assert!(csv.starts_with("metric,label,env,stratum,seed,end,training\n") && csv.contains("\ncorr,d2q,Hopper-v5,,1,0.3,0.4\n"), "{csv}");
    assert_one_line_error(&d2q(&["report", dir, "--seeds"], root.path()), &["--seeds", "add --metric KEY"]);

    let out = d2q(&["plot", dir, "--metric", "corr", "--out", "corr-figure"], root.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(png_facts(&root.path().join("corr-figure.png"), [31, 119, 180]).3, "the first label's line is drawn");
    // The report's end values as intervals: d2q's two runs (1 and 3) have a bar in its colour,
    // td3's one run a dot and no bar; the labels carry their runs.
    let out = d2q(&["plot", dir, "--metric", "bias_mean", "--window", "2", "--intervals", "--out", "bias-intervals"], root.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let png = root.path().join("bias-intervals.png");
    assert!(png_facts(&png, [31, 119, 180]).3, "d2q's interval is drawn");
    assert!(!png_facts(&png, [255, 127, 14]).3, "td3's one run has no interval");
    let svg = fs::read_to_string(root.path().join("bias-intervals.svg")).unwrap();
    assert!(svg.contains("d2q (n=2)") && svg.contains("td3 (n=1)"), "{svg}");
    let out = d2q(&["plot", dir, "--intervals", "--seeds"], root.path());
    assert_one_line_error(&out, &["--intervals", "--seeds"]);
    // Over training: the default file says so; the return has no such part.
    let out = d2q(&["plot", dir, "--metric", "corr", "--intervals", "--at", "training"], root.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let svg = fs::read_to_string(root.path().join("corr-training-intervals.svg")).unwrap();
    assert!(svg.contains("corr, mean over training"), "{svg}");
    assert_one_line_error(&d2q(&["plot", dir, "--intervals", "--at", "training"], root.path()), &["--at training", "--metric KEY"]);

    let before = snapshot(root.path());
    let out = d2q(&["report", dir, "--metric", "bias_man"], root.path());
    assert_one_line_error(&out, &["--metric bias_man: no run logs `bias_man`", "return_mean", "bias_mean", "corr"]);
    let out = d2q(&["report", dir, "--metric", "corr", "--metric", "bias_man", "--out", "both"], root.path());
    assert_one_line_error(&out, &["--metric bias_man: no run logs `bias_man`"]);
    let out = d2q(&["plot", dir, "--metric", "bias_man"], root.path());
    assert_one_line_error(&out, &["no run logs `bias_man`"]);
    assert_eq!(snapshot(root.path()), before, "nothing written");
}

#[test]
fn metrics_of_committed_result_folders_report_and_plot_old_ones_included() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    // A study from before the bias columns: eval.csv only, without metrics.jsonl.
    let old = repo.join("docs/results/mujoco-100k/d2q");
    let out = stdout(&d2q(&["report", old.to_str().unwrap(), "--metric", "return_std", "--bootstrap-reps", "100"], &repo));
    assert!(out.contains("| d2q |") && out.contains("| td3 |") && out.contains("(n=5)"), "{out}");
    let out = d2q(&["report", old.to_str().unwrap(), "--metric", "bias_mean"], &repo);
    assert_one_line_error(&out, &["no run logs `bias_mean`", "the runs log: return_mean, return_std, length_mean"]);
    let dir = tempfile::tempdir().unwrap();
    let figure = dir.path().join("std");
    let out = d2q(&["plot", old.to_str().unwrap(), "--metric", "length_mean", "--out", figure.to_str().unwrap()], &repo);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(figure.with_extension("svg").is_file());
}

#[test]
fn report_sets_a_published_table_beside_its_rows_and_tests_each_against_its_algorithm() {
    let dir = tempfile::tempdir().unwrap();
    let runs = synthetic_table(dir.path());
    let reference = "name = \"paper\"\nsource = \"A paper's Table 1\"\nseeds = 5\n\n[max_average_return.td3]\nHopper = [100, 20]\n\n\
                     [max_average_return.d2q]\nReacher = [-3.0, 0.5]\nAnt = [5000, 600]\n\n[max_average_return.ppo]\nHopper = 90\n";
    fs::write(dir.path().join("paper.toml"), reference).unwrap();
    let mut args: Vec<&str> = vec!["report"];
    args.extend(runs.iter().map(String::as_str));
    args.extend(["--reference", "paper.toml"]);
    let printed = stdout(&d2q(&args, dir.path()));
    let section = &printed[printed.find("## Beside paper").expect("the section")..];
    assert!(section.contains("A paper's Table 1 (paper: mean ± std over 5 seeds, as published;"), "{section}");
    assert!(!section.contains("Other budgets"), "the file names no budget: {section}");
    // Published rows on the report's envs only (no Ant column), the mean alone where no std is given.
    assert!(section.contains("| d2q (paper) | – | -3.00 ± 0.50 |") && section.contains("| ppo (paper) | 90.00 | – |"), "{section}");
    assert!(section.contains("| td3 (paper) | 100.00 ± 20.00 | – |"), "{section}");
    // TD3's flat seeds at 100, 120, 140: mean 120, sample std 20 over 3, against 100 ± 20 over 5.
    let welch = d2q_cli::statistics::welch_t_test(
        d2q_cli::statistics::Summary { mean: 120.0, std: 20.0, n: 3 },
        d2q_cli::statistics::Summary { mean: 100.0, std: 20.0, n: 5 },
    )
    .unwrap();
    assert!(section.contains(&format!("| td3 minus paper | +20.00 (p={:.3}) | – |", welch.p_value)), "{section}");
    // D2Q's one Reacher seed has max average return -6.75 (-10 + 0.5 i: the mean of i = 2..11).
    assert!(section.contains("| d2q minus paper | – | -3.75 (no test) |"), "{section}");
    // The CSV gains the published columns, empty where the row's algorithm has no published result.
    args.push("--csv");
    let csv = stdout(&d2q(&args, dir.path()));
    assert!(csv.lines().next().unwrap().ends_with(",published,published_mean,published_std,published_seeds,published_difference,published_p"), "{csv}");
    let td3 = csv.lines().find(|l| l.starts_with("td3,Hopper-v5,")).unwrap();
    assert!(td3.ends_with(&format!(",paper,100,20,5,20,{}", welch.p_value)), "{td3}");
    let d2q_hopper = csv.lines().find(|l| l.starts_with("d2q,Hopper-v5,")).unwrap();
    assert!(d2q_hopper.ends_with(",paper,,,,,"), "{d2q_hopper}");

    // `d2q plot` draws the same table's levels on the curves.
    let mut plot: Vec<&str> = vec!["plot"];
    plot.extend(runs.iter().map(String::as_str));
    plot.extend(["--reference", "paper.toml", "--out", "curves"]);
    assert!(stdout(&d2q(&plot, dir.path())).contains("curves.png"));
    let (_, _, colours, _) = png_facts(&dir.path().join("curves.png"), [31, 119, 180]);
    assert!(colours > 20, "a figure is drawn");
    plot.extend(["--metric", "return_std"]);
    assert_one_line_error(&d2q(&plot, dir.path()), &["--reference draws published max average returns on the learning curves"]);

    // A table of another budget says so: these runs trained 55 steps.
    fs::write(dir.path().join("paper.toml"), reference.replace("seeds = 5\n", "seeds = 5\nsteps = 1000000\n")).unwrap();
    let printed = stdout(&d2q(&args[..args.len() - 1], dir.path()));
    assert!(printed.contains(" **Other budgets:** these runs trained 55 steps, the published ones 1,000,000: "), "{printed}");

    // Bad input: one line, nothing written.
    let mut bad = args.clone();
    bad.pop();
    bad.extend(["--metric", "return_std"]);
    assert_one_line_error(&d2q(&bad, dir.path()), &["--reference sets published max average returns", "drop --metric"]);
    fs::write(dir.path().join("paper.toml"), reference.replace("[100, 20]", "[100, -1]")).unwrap();
    let mut written = args.clone();
    written.pop();
    written.extend(["--out", "table"]);
    assert_one_line_error(&d2q(&written, dir.path()), &["--reference paper.toml: `max_average_return.td3.Hopper` = [100, -1]"]);
    assert!(!dir.path().join("table.md").exists() && !dir.path().join("table.csv").exists());
}
