//! `d2q eval`: a trained run's policy evaluated again, on its own env or a changed one.

mod common;

use std::fs;
use std::path::Path;

use common::{assert_one_line_error, d2q, repository_commit, words};

/// A short TD3 run on InvertedPendulum-v5 (its final checkpoint kept), trained into `dir/run`
/// in float32 on every machine: the video test compares native and Gymnasium episodes of this
/// policy step for step, which holds for its float32 weights (a policy trained in bf16, as
/// `"auto"` gives on AMX, ended its first episode one step apart between the two).
fn trained(dir: &Path) {
    let out = d2q(
        &words("train --algo td3 --env InvertedPendulum-v5 --steps 2000 --run-dir run --quiet --set start_steps=1000 --set eval_every=1000 --set agent.hidden=[32,32] --set agent.precision=f32"),
        dir,
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// The returns of `--out`'s rows.
fn returns(csv: &str) -> Vec<f64> {
    csv.lines().skip(1).map(|line| line.split(',').nth(1).unwrap().parse().unwrap()).collect()
}

#[test]
fn the_runs_own_settings_give_its_final_evaluation_and_the_weights_can_come_from_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    trained(dir.path());
    let eval_csv = fs::read_to_string(dir.path().join("run/eval.csv")).unwrap();
    let final_mean: f64 = eval_csv.lines().last().unwrap().split(',').nth(1).unwrap().parse().unwrap();

    let out = d2q(&words("eval run --quiet --out episodes.csv"), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("over 10 episodes from seed 100 (final weights in run)"), "{stdout}");
    let csv = fs::read_to_string(dir.path().join("episodes.csv")).unwrap();
    assert_eq!(csv.lines().next().unwrap(), "episode,return,length,reward_survive");
    let got = returns(&csv);
    assert_eq!(got.len(), 10);
    let mean = got.iter().sum::<f64>() / 10.0;
    assert!((mean - final_mean).abs() < 1e-9, "eval's mean {mean} against the run's final evaluation {final_mean}");
    // The estimation bias, measured as the trainer's evaluations measure it.
    let header: Vec<&str> = eval_csv.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = eval_csv.lines().last().unwrap().split(',').collect();
    let column = |name: &str| last[header.iter().position(|h| *h == name).unwrap()].parse::<f64>().unwrap();
    let expected = format!("estimation bias Q - G: {:+.2} ± {:.2} over {} states", column("bias_mean"), column("bias_std"), column("bias_states"));
    assert!(stdout.contains(&expected), "{expected} in {stdout}");
    assert!(!String::from_utf8_lossy(&out.stderr).contains("note:"), "the machine and build that trained it: no note");
    // A run trained on another CPU kind: evaluated all the same, with a note saying why its
    // episodes can part from its own evaluations.
    let log = dir.path().join("run/machine.log");
    let line = fs::read_to_string(&log).unwrap();
    let (version, _) = line.split_once(", ").unwrap();
    fs::write(&log, format!("{version}, Made-up CPU, 2 logical CPUs, flags: avx2\n")).unwrap();
    let out = d2q(&words("eval run --quiet --episodes 1"), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("note: run trained with CPU Made-up CPU, flags: avx2, not ") && stderr.contains("part from its own evaluations"), "{stderr}");
    fs::write(&log, line).unwrap();

    // The final checkpoint holds the same agent; without the final weights it is the fallback.
    let checkpoint = "run/checkpoints/step-000000002000.ckpt";
    let out = d2q(&["eval", "run", "--quiet", "--out", "from_checkpoint.csv", "--checkpoint", checkpoint], dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(returns(&fs::read_to_string(dir.path().join("from_checkpoint.csv")).unwrap()), got);
    for file in ["actor", "critic", "actor_target", "critic_target"] {
        fs::remove_file(dir.path().join(format!("run/{file}.safetensors"))).unwrap();
    }
    let out = d2q(&words("eval run --quiet --episodes 2 --seed 5"), dir.path());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains("over 2 episodes from seed 5 (checkpoint of step 2000"), "{stdout}");
}

#[test]
fn changed_envs_noise_and_bad_requests() {
    let dir = tempfile::tempdir().unwrap();
    trained(dir.path());
    let out = d2q(&words("eval run --quiet --episodes 3 --explore --set env_options.reset_noise_scale=0.1 --out noisy.csv"), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("with exploration noise"));
    assert_eq!(returns(&fs::read_to_string(dir.path().join("noisy.csv")).unwrap()).len(), 3);

    let cases: [(&str, &[&str]); 5] = [
        (
            "eval run --env Hopper-v5",
            &["Hopper-v5 has 11-dim observations and 3-dim actions", "trained on InvertedPendulum-v5 with 4-dim observations and 1-dim actions"],
        ),
        ("eval run --set agent.lr=1", &["--set agent.lr", "changes only the env"]),
        ("eval run --set env_options.reset_noise_scale=-1", &["--set env_options.reset_noise_scale=-1", "must be a non-negative number"]),
        ("eval run --episodes 0", &["--episodes 0"]),
        ("eval nowhere", &["nowhere: no run there"]),
    ];
    for (line, needles) in cases {
        assert_one_line_error(&d2q(&words(line), dir.path()), needles);
    }
    let out = d2q(&words("eval run --checkpoint run/config.toml"), dir.path());
    assert_one_line_error(&out, &["run/config.toml"]);

    // A run whose config names a plugin this binary lacks: the file once, and which binary to use.
    let config = dir.path().join("run/config.toml");
    let text = fs::read_to_string(&config).unwrap();
    fs::write(&config, text.replace("critic = \"mlp\"", "critic = \"residual-mlp\"")).unwrap();
    let out = d2q(&words("eval run --quiet"), dir.path());
    assert_one_line_error(&out, &["unknown critic `residual-mlp`", "trained by a binary with its own plugins? evaluate it with that binary"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.matches("config.toml").count(), 1, "the file is named once: {stderr}");
    // A plugin binary's run records the binary in machine.log; the error then names it.
    let log = dir.path().join("run/machine.log");
    let line = fs::read_to_string(&log).unwrap();
    // It names the commit d2q was built from (none outside a git checkout).
    match repository_commit() {
        Some(head) => assert!(line.starts_with(&format!("step 0: d2q 0.1.0 commit {head}")), "{line}"),
        None => assert!(!line.contains(" commit "), "{line}"),
    }
    let (version, cpu) = line.split_once(", ").unwrap();
    fs::write(&log, format!("{version} (binary d2q-residual), {cpu}")).unwrap();
    let out = d2q(&words("eval run --quiet"), dir.path());
    assert_one_line_error(&out, &["unknown critic `residual-mlp`", "run was trained by `d2q-residual`, which has that plugin: `d2q-residual eval run`"]);
}

/// The frames of a GIF file: (width, height, RGBA pixels) each.
fn gif_frames(path: &Path) -> Vec<(u16, u16, Vec<u8>)> {
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = options.read_info(fs::File::open(path).unwrap()).unwrap();
    let mut frames = Vec::new();
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        frames.push((frame.width, frame.height, frame.buffer.to_vec()));
    }
    frames
}

#[test]
fn a_video_films_the_policy_and_bad_video_requests_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    trained(dir.path());
    let out = d2q(&words("eval run --quiet --episodes 2 --out episodes.csv --video film.gif --width 64 --height 48"), dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    if stderr.contains("no EGL context") {
        // Without EGL the numbers still come, then one line and exit 1.
        assert!(String::from_utf8_lossy(&out.stdout).contains("return") && !out.status.success(), "{stderr}");
        eprintln!("skipped, this machine has no EGL: {stderr}");
        return;
    }
    assert!(out.status.success(), "{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    // InvertedPendulum-v5 runs at 25 steps per second: every move filmed, 4/100 s each.
    assert!(stdout.contains("film.gif") && stdout.contains("64x48 at 25.0 frames per second"), "{stdout}");
    let rows = fs::read_to_string(dir.path().join("episodes.csv")).unwrap();
    let first_length: usize = rows.lines().nth(1).unwrap().split(',').nth(2).unwrap().parse().unwrap();
    let frames = gif_frames(&dir.path().join("film.gif"));
    assert_eq!(frames.len(), first_length + 1, "the reset and every step of the first episode only");
    assert!(frames.iter().all(|(w, h, _)| (*w, *h) == (64, 48)));
    assert!(frames.first().unwrap().2 != frames.last().unwrap().2, "the pole and cart move");
    // Gymnasium's own env films through Gymnasium's renderer: the same frames, within rendering noise.
    let gym = d2q(&words("eval run --quiet --episodes 1 --env gym:InvertedPendulum-v5 --video gym.gif --width 64 --height 48"), dir.path());
    assert!(gym.status.success(), "{}", String::from_utf8_lossy(&gym.stderr));
    let gym_frames = gif_frames(&dir.path().join("gym.gif"));
    assert_eq!(gym_frames.len(), frames.len());
    let (ours, theirs) = (&frames.last().unwrap().2, &gym_frames.last().unwrap().2);
    let mean = ours.iter().zip(theirs).map(|(a, b)| f64::from(a.abs_diff(*b))).sum::<f64>() / ours.len() as f64;
    assert!(mean < 2.0, "native and Gymnasium frames differ by {mean:.2} per byte");
    // The evaluation is the same with and without filming.
    let plain = d2q(&words("eval run --quiet --episodes 2"), dir.path());
    assert!(stdout.starts_with(String::from_utf8_lossy(&plain.stdout).trim_end()), "{stdout}");

    fs::write(dir.path().join("film.gif"), "earlier").unwrap();
    let cases: [(&str, &[&str]); 5] = [
        ("eval run --video film.mp4", &["--video film.mp4", "GIF videos only"]),
        ("eval run --video no/such/film.gif", &["the folder no/such does not exist"]),
        ("eval run --video film.gif --video-episodes 0", &["--video-episodes 0"]),
        ("eval run --video film.gif --camera top", &["no camera `top`"]),
        ("eval run --video film.gif --fps=-3", &["--fps -3"]),
    ];
    for (line, needles) in cases {
        assert_one_line_error(&d2q(&words(line), dir.path()), needles);
    }
    // No EGL (glvnd pointed at no vendor library): the evaluation prints, then one line; no file.
    let no_egl = std::process::Command::new(env!("CARGO_BIN_EXE_d2q"))
        .args(words("eval run --quiet --episodes 1 --video film.gif"))
        .current_dir(dir.path())
        .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent/vendor.json")
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&no_egl.stdout).contains("return"), "{no_egl:?}");
    assert_one_line_error(&no_egl, &["no video written to film.gif", "no EGL context", "libegl1"]);
    assert_eq!(fs::read_to_string(dir.path().join("film.gif")).unwrap(), "earlier", "a refused request leaves the earlier file");
    assert!(!dir.path().join("film.mp4").exists());
}

#[test]
fn steps_out_has_every_steps_values_and_the_python_snippet_rebuilds_the_networks_from_them() {
    let dir = tempfile::tempdir().unwrap();
    trained(dir.path());
    let out = d2q(&words("eval run --quiet --episodes 2 --out episodes.csv --steps-out steps.csv"), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let steps = fs::read_to_string(dir.path().join("steps.csv")).unwrap();
    let header: Vec<&str> = steps.lines().next().unwrap().split(',').collect();
    let expected = ["episode", "t", "obs_0", "obs_1", "obs_2", "obs_3", "action_0", "reward", "return", "counted", "q", "q1", "q2"];
    assert_eq!(header, expected);
    let lengths: Vec<usize> =
        fs::read_to_string(dir.path().join("episodes.csv")).unwrap().lines().skip(1).map(|l| l.split(',').nth(2).unwrap().parse().unwrap()).collect();
    assert_eq!(steps.lines().count() - 1, lengths.iter().sum::<usize>(), "a row per step of every episode");
    // TD3's estimate is q1; the last step's return is its reward.
    let rows: Vec<Vec<&str>> = steps.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert!(rows.iter().all(|r| r[10] == r[11]), "q = q1 for TD3");
    let last = rows.iter().rfind(|r| r[0] == "0").unwrap();
    assert_eq!(last[7].parse::<f64>().unwrap(), last[8].parse::<f64>().unwrap(), "G of the last step is its reward");

    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let snippet = std::process::Command::new(repo.join(".venv/bin/python"))
        .arg(repo.join("examples/python/load_run.py"))
        .args(["run", "steps.csv"])
        .current_dir(dir.path())
        .output()
        .expect("the venv's python starts");
    let printed = String::from_utf8_lossy(&snippet.stdout);
    assert!(snippet.status.success(), "{printed}{}", String::from_utf8_lossy(&snippet.stderr));
    assert!(printed.contains("the rebuilt networks match d2q's actions and Q values"), "{printed}");

    // The error-correlation snippet's plain correlation is d2q's own.
    let d2q_line = String::from_utf8_lossy(&out.stdout);
    let printed = error_correlation_snippet(&repo, dir.path(), "steps.csv");
    let theirs = number_after(&d2q_line, "correlation of their errors ");
    let ours = number_after(&printed, "errors' correlation ");
    assert!((theirs - ours).abs() <= 1.1e-3, "d2q: {d2q_line}, snippet: {printed}");
}

/// What `examples/python/error_correlation.py FILE` prints, run in `dir` with the venv's python.
fn error_correlation_snippet(repo: &Path, dir: &Path, file: &str) -> String {
    let out = std::process::Command::new(repo.join(".venv/bin/python"))
        .arg(repo.join("examples/python/error_correlation.py"))
        .arg(file)
        .current_dir(dir)
        .output()
        .expect("the venv's python starts");
    let printed = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{printed}{}", String::from_utf8_lossy(&out.stderr));
    printed
}

/// The number that follows `label` in `text`.
fn number_after(text: &str, label: &str) -> f64 {
    let rest = &text[text.find(label).unwrap_or_else(|| panic!("no `{label}` in {text}")) + label.len()..];
    let number: String = rest.chars().take_while(|c| c.is_ascii_digit() || *c == '.' || *c == '-').collect();
    number.parse().unwrap_or_else(|_| panic!("no number after `{label}` in {text}"))
}

#[test]
fn the_error_correlation_snippet_takes_the_returns_trend_out_of_both_errors() {
    // Both critics underestimate by half the return, plus noises of their own that do not
    // correlate: the plain correlation is near 1 through the shared trend, the one given G near 0.
    // A row whose return does not count (its tail cut by a time limit) would break both.
    let dir = tempfile::tempdir().unwrap();
    let mut csv = String::from("episode,t,obs_0,action_0,reward,return,counted,q,q1,q2\n");
    for t in 0..400 {
        let g = t as f64;
        let (q1, q2) = (0.5 * g + 3.0 * (1.3 * g).sin(), 0.5 * g + 3.0 * (2.9 * g + 1.0).cos());
        csv += &format!("0,{t},0,0,1,{g},true,{q1},{q1},{q2}\n");
    }
    csv += "0,400,0,0,1,5000,false,-5000,-5000,9000\n";
    fs::write(dir.path().join("made.csv"), csv).unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let printed = error_correlation_snippet(&repo, dir.path(), "made.csv");
    assert!(printed.contains("400 states"), "{printed}");
    assert!(number_after(&printed, "errors' correlation ") > 0.99, "{printed}");
    assert!(number_after(&printed, "given G ").abs() < 0.1, "{printed}");
    assert!((number_after(&printed, "q1 - q2 sd ") - 3.0).abs() < 0.2, "two unit-free noises of amplitude 3: {printed}");
}
