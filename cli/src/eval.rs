//! `d2q eval RUN_DIR`: evaluate a trained policy under your own protocol, on the run's env or a
//! changed one, and write one row per episode.

use std::path::PathBuf;

use d2q_framework::config::{self, Override, RunConfig};
use d2q_framework::policy_evaluation::{evaluate_policy, EvalOptions, Evaluation, Film};
use d2q_framework::run::estimation_bias::EstimationBias;

use crate::gif_video::GifVideo;
use crate::output_file::write_all_or_nothing;
use crate::parse_override;

/// `d2q eval`'s arguments.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Run directory of an earlier `d2q train` (its config.toml and final weights, or its newest checkpoint when unfinished)
    pub run_dir: PathBuf,
    /// Episodes to run
    #[arg(long, default_value_t = 10)]
    pub episodes: u64,
    /// Seed of the first reset [default: the run's evaluation seed, so that the run's own settings give its final evaluation]
    #[arg(long)]
    pub seed: Option<u64>,
    /// Take the weights from this checkpoint file instead
    #[arg(long, value_name = "FILE")]
    pub checkpoint: Option<PathBuf>,
    /// Evaluate on another env (with the same observation and action shapes)
    #[arg(long)]
    pub env: Option<String>,
    /// Change an env option, for example --set env_options.xml_file=./heavy_hopper.xml (repeatable; only env keys)
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_override)]
    pub overrides: Vec<Override>,
    /// Act with the training's exploration noise instead of deterministically
    #[arg(long)]
    pub explore: bool,
    /// Write one row per episode (return, length, the env's info summed over the episode) to this CSV file
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    /// Write one row per step (episode, t, the observation, the agent's action in [-1, 1], reward, the discounted return G from there, whether G counts for the bias, and the agent's value estimates q, q1, q2) to this CSV file
    #[arg(long, value_name = "FILE.csv")]
    pub steps_out: Option<PathBuf>,
    /// Film the first episodes into this animated GIF (offscreen MuJoCo rendering on EGL; a gym: env renders through Gymnasium)
    #[arg(long, value_name = "FILE.gif")]
    pub video: Option<PathBuf>,
    /// Frame width in pixels
    #[arg(long, default_value_t = 480, requires = "video")]
    pub width: u32,
    /// Frame height in pixels
    #[arg(long, default_value_t = 480, requires = "video")]
    pub height: u32,
    /// Playback rate: env steps per second of video [default: the env's real time, 1/dt, as Gymnasium's render_fps]
    #[arg(long, requires = "video")]
    pub fps: Option<f64>,
    /// Episodes to film, from the first
    #[arg(long, default_value_t = 1, requires = "video")]
    pub video_episodes: u64,
    /// Film from this camera of the model (for example `track`, which follows the body) [default: Gymnasium's view of the task]
    #[arg(long, requires = "video")]
    pub camera: Option<String>,
    /// No progress bar
    #[arg(long, short)]
    pub quiet: bool,
}

/// Runs `d2q eval`.
pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let saved = args.run_dir.join("config.toml");
    anyhow::ensure!(saved.is_file(), "{}: no run there (no config.toml); give the directory of an earlier `d2q train`", args.run_dir.display());
    if let Some(bad) = args.overrides.iter().find(|o| o.key != "env" && !o.key.starts_with("env_options.")) {
        anyhow::bail!("--set {}: d2q eval changes only the env (env, env_options.KEY); the agent is the trained one", bad.key);
    }
    // The error names the file and line already; a plugin this binary lacks gets a hint.
    let trained: RunConfig = config::load(Some(&saved), &[]).map_err(|e| plugin_hint(e, &args.run_dir))?.run;
    let mut overrides = Vec::new();
    if let Some(env) = &args.env {
        overrides.push(Override::new("env", toml::Value::String(env.clone()), format!("--env {env}")));
        if env != &trained.env {
            // The trained env's options belong to it, not to another env.
            overrides.push(Override::new("env_options", toml::Value::Table(toml::Table::new()), format!("--env {env}")));
        }
    }
    overrides.extend(args.overrides.iter().cloned());
    anyhow::ensure!(args.episodes >= 1, "--episodes 0: evaluate at least one episode");
    anyhow::ensure!(args.video_episodes >= 1, "--video-episodes 0: film at least one episode, or leave out --video");
    let mut video = args.video.as_deref().map(|path| GifVideo::new(path, args.fps)).transpose()?;
    let resolved = config::load(Some(&saved), &overrides)?;
    let options = EvalOptions { episodes: args.episodes, seed: args.seed, checkpoint: args.checkpoint.clone(), explore: args.explore, progress: !args.quiet };
    let film = video.as_mut().map(|sink| Film {
        width: args.width,
        height: args.height,
        camera: args.camera.clone(),
        episodes: args.video_episodes.min(args.episodes),
        sink,
    });
    let evaluation = evaluate_policy(&resolved, &trained, &args.run_dir, &options, film)?;
    let mut files = Vec::new();
    if let Some(out) = &args.out {
        files.push((out.clone(), episodes_csv(&evaluation).into_bytes()));
    }
    if let Some(out) = &args.steps_out {
        files.push((out.clone(), steps_csv(&evaluation).into_bytes()));
    }
    write_all_or_nothing(&files)?;
    let (ret, ret_std) = evaluation.mean_std(|e| e.ret);
    let (len, len_std) = evaluation.mean_std(|e| e.length as f64);
    println!(
        "{} on {}: return {ret:.1} ± {ret_std:.1}, length {len:.1} ± {len_std:.1} over {} episodes from seed {} ({}{})",
        resolved.run.algo,
        resolved.run.env,
        evaluation.episodes.len(),
        evaluation.seed,
        evaluation.weights,
        if args.explore { ", with exploration noise" } else { "" }
    );
    if let Some(line) = evaluation.states.as_ref().and_then(|states| bias_line(&states.bias())) {
        println!("{line}");
    }
    if let Some(note) = machine_note(&args.run_dir) {
        eprintln!("{note}");
    }
    if let (Some(video), Some(path)) = (video, &args.video) {
        if let Some(why) = &evaluation.not_filmed {
            anyhow::bail!("no video written to {}: {why}", path.display());
        }
        let (frames, (width, height), fps) = (video.frames(), video.size(), video.playback_fps());
        video.finish()?;
        println!("{}: {frames} frames of {width}x{height} at {fps:.1} frames per second", path.display());
    }
    Ok(())
}

/// `err` with a hint when it names a plugin this binary does not have: a run trained by a binary
/// with its own plugins (`d2q-layernorm`) is evaluated by that binary.
fn plugin_hint(err: anyhow::Error, run_dir: &std::path::Path) -> anyhow::Error {
    let text = err.to_string();
    if !["unknown algorithm", "unknown critic", "unknown replay buffer", "unknown env"].iter().any(|what| text.contains(what)) {
        return err;
    }
    let log = std::fs::read_to_string(run_dir.join(d2q_framework::run_dir::MACHINE_LOG)).unwrap_or_default();
    match log.lines().rev().find_map(d2q_framework::run::machine::binary_of) {
        Some(binary) => {
            anyhow::anyhow!("{text} ({} was trained by `{binary}`, which has that plugin: `{binary} eval {}`)", run_dir.display(), run_dir.display())
        }
        None => anyhow::anyhow!(
            "{text} (was {} trained by a binary with its own plugins? evaluate it with that binary: `<that binary> eval {}`)",
            run_dir.display(),
            run_dir.display()
        ),
    }
}

/// A note when the run last trained on another CPU kind or with another d2q build than this
/// process: its policy then acts in other last bits here, so episodes can part from the run's own
/// evaluations after a while. `None` when nothing differs or machine.log cannot tell.
fn machine_note(run_dir: &std::path::Path) -> Option<String> {
    let log = std::fs::read_to_string(run_dir.join(d2q_framework::run_dir::MACHINE_LOG)).ok()?;
    let trained = log.lines().rev().find(|line| !line.trim().is_empty())?;
    let differences = d2q_framework::run::machine::numeric_differences(trained, &d2q_framework::run::machine::log_line(0));
    (!differences.is_empty()).then(|| {
        format!(
            "note: {} trained with {}: its actions here can differ in the last bits, and its episodes part from its own evaluations after a while",
            run_dir.display(),
            differences.join(" and ")
        )
    })
}

/// The estimation bias as one line: `Q - G` over the counted states, and for twin critics each
/// critic's and their errors' correlation; `None` when no state counted.
fn bias_line(bias: &EstimationBias) -> Option<String> {
    let (mean, std) = (bias.mean?, bias.std?);
    let relative = bias.normalized.map_or(String::new(), |n| format!(" ({:+.1}% of mean |G|)", 100.0 * n));
    let twins = bias.twins.as_ref().map_or(String::new(), |t| {
        let show = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:+.2}"));
        format!("; q1 {}, q2 {}, correlation of their errors {}", show(t.q1), show(t.q2), t.error_corr.map_or("-".to_owned(), |c| format!("{c:.3}")))
    });
    Some(format!("estimation bias Q - G: {mean:+.2} ± {std:.2} over {} states{relative}{twins}", bias.states))
}

/// `episode,t,obs_0..,action_0..,reward,return,counted[,q,q1,q2]`, one row per step: what the
/// estimation bias is measured from, for analysis outside d2q (a return that does not count has
/// its tail cut by a time limit).
fn steps_csv(evaluation: &Evaluation) -> String {
    let first = evaluation.episodes.iter().map(|e| &e.trajectory).find(|t| !t.rewards.is_empty());
    let (obs_dim, act_dim) = first.map_or((0, 0), |t| (t.obs.len() / t.rewards.len(), t.actions.len() / t.rewards.len()));
    let states = evaluation.states.as_ref();
    let mut header: Vec<String> = vec!["episode".into(), "t".into()];
    header.extend((0..obs_dim).map(|i| format!("obs_{i}")));
    header.extend((0..act_dim).map(|i| format!("action_{i}")));
    header.extend(["reward".into(), "return".into(), "counted".into()]);
    if let Some(states) = states {
        header.push("q".into());
        if states.estimates.twins.is_some() {
            header.extend(["q1".into(), "q2".into()]);
        }
    }
    let mut csv = header.join(",") + "\n";
    let mut row_index = 0;
    for (episode, e) in evaluation.episodes.iter().enumerate() {
        let trajectory = &e.trajectory;
        for t in 0..trajectory.rewards.len() {
            let mut row: Vec<String> = vec![episode.to_string(), t.to_string()];
            row.extend(trajectory.obs[t * obs_dim..(t + 1) * obs_dim].iter().map(f32::to_string));
            row.extend(trajectory.actions[t * act_dim..(t + 1) * act_dim].iter().map(f32::to_string));
            row.push(trajectory.rewards[t].to_string());
            if let Some(states) = states {
                row.extend([states.returns[row_index].to_string(), states.counted[row_index].to_string(), states.estimates.estimate[row_index].to_string()]);
                if let Some([q1, q2]) = &states.estimates.twins {
                    row.extend([q1[row_index].to_string(), q2[row_index].to_string()]);
                }
            } else {
                row.extend([String::new(), String::new()]);
            }
            csv += &(row.join(",") + "\n");
            row_index += 1;
        }
    }
    csv
}

/// `episode,return,length,<info names>`, one row per episode.
fn episodes_csv(evaluation: &Evaluation) -> String {
    let names: Vec<&str> = evaluation.episodes.first().map(|e| e.info.iter().map(|(n, _)| n.as_str()).collect()).unwrap_or_default();
    let mut csv = std::iter::once("episode,return,length").chain(names.iter().copied()).collect::<Vec<_>>().join(",") + "\n";
    for (index, episode) in evaluation.episodes.iter().enumerate() {
        let info = names.iter().map(|name| episode.info.iter().find(|(n, _)| n == name).map_or(String::new(), |(_, v)| v.to_string()));
        let row: Vec<String> = [index.to_string(), episode.ret.to_string(), episode.length.to_string()].into_iter().chain(info).collect();
        csv += &(row.join(",") + "\n");
    }
    csv
}
