//! A sweep's plan: the cross product of the grid's axes, times the seeds, as runs whose configs
//! are all resolved (and so validated) before anything is written or trained.

use d2q_framework::config::{self, Override, RunConfig};

use crate::manifest::{display_value, Setting};
use crate::sweep_file::Point;

/// One value of a grid axis, with where it was written (for error messages).
#[derive(Clone, Debug, PartialEq)]
pub struct GridValue {
    /// The value.
    pub value: toml::Value,
    /// `--grid agent.beta=0.5`, or `configs/x.toml:12: `agent.beta` = 0.5`.
    pub origin: String,
}

/// A config key and the values a sweep gives it.
#[derive(Clone, Debug, PartialEq)]
pub struct GridAxis {
    /// Dotted config key.
    pub key: String,
    /// The values, none twice.
    pub values: Vec<GridValue>,
}

/// The seeds of a sweep, with where they were written.
#[derive(Clone, Debug, PartialEq)]
pub struct Seeds {
    /// The seeds, none twice.
    pub seeds: Vec<u64>,
    /// `--seeds 0..5` or the file and line of `sweep.seeds`.
    pub origin: String,
}

impl GridAxis {
    /// An axis; fails on an empty list, a repeated value, or a key a grid cannot vary.
    pub fn new(key: &str, values: Vec<GridValue>, origin: &str) -> anyhow::Result<Self> {
        anyhow::ensure!(!values.is_empty(), "{origin}: a grid axis needs at least one value");
        anyhow::ensure!(key != "seed", "{origin}: seeds are not a grid axis; give them with --seeds 0..5 (or `seeds` in [sweep])");
        for (i, v) in values.iter().enumerate() {
            anyhow::ensure!(!values[..i].iter().any(|earlier| earlier.value == v.value), "{origin}: the value {} is listed twice", display_value(&v.value));
        }
        Ok(Self { key: key.to_owned(), values })
    }

    /// Parses `--grid KEY=V1,V2,...`; values are TOML (`[64, 64]`, `"x"`) or plain strings, split
    /// at commas outside brackets and quotes.
    pub fn parse(arg: &str) -> anyhow::Result<Self> {
        let origin = format!("--grid {arg}");
        let (key, raw) = arg.split_once('=').ok_or_else(|| anyhow::anyhow!("{origin}: expected KEY=V1,V2,... (for example --grid agent.lambda=0,1,2,4)"))?;
        let key = key.trim();
        let values = split_values(raw)
            .into_iter()
            .map(|raw| {
                let parsed: Override = format!("{key}={raw}").parse().map_err(|e: String| anyhow::anyhow!("{origin}: {e}"))?;
                Ok(GridValue { value: parsed.value, origin: format!("--grid {key}={raw}") })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Self::new(key, values, &origin)
    }
}

/// Splits `a,[1, 2],"x,y"` at the commas that are not inside brackets, braces or quotes.
fn split_values(raw: &str) -> Vec<String> {
    let (mut values, mut current, mut depth, mut quote) = (Vec::new(), String::new(), 0i32, None);
    for c in raw.chars() {
        match (c, quote) {
            ('"' | '\'', None) => quote = Some(c),
            (c, Some(q)) if c == q => quote = None,
            ('[' | '{', None) => depth += 1,
            (']' | '}', None) => depth -= 1,
            (',', None) if depth == 0 => {
                values.push(current.trim().to_owned());
                current.clear();
                continue;
            }
            _ => {}
        }
        current.push(c);
    }
    values.push(current.trim().to_owned());
    values.into_iter().filter(|v| !v.is_empty()).collect()
}

/// Parses seeds: a range `START..END` (END excluded, as in Rust: `0..5` is 0 to 4), a list
/// `0,3,7`, or both (`0..3,10`).
pub fn parse_seeds(text: &str) -> Result<Vec<u64>, String> {
    let mut seeds = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let number = |s: &str| {
            s.trim().parse::<u64>().map_err(|_| format!("`{s}` is not a seed (a non-negative integer); write a range like 0..5 or a list like 0,1,2"))
        };
        match part.split_once("..") {
            Some((start, end)) => {
                let (start, end) = (number(start)?, number(end)?);
                if end <= start {
                    return Err(format!("the range {part} is empty; write START..END with END above START (0..5 is seeds 0 to 4)"));
                }
                seeds.extend(start..end);
            }
            None => seeds.push(number(part)?),
        }
    }
    if seeds.is_empty() {
        return Err("no seeds given; write a range like 0..5 or a list like 0,1,2".into());
    }
    if let Some(twice) = seeds.iter().enumerate().find(|&(i, s)| seeds[..i].contains(s)).map(|(_, s)| *s) {
        return Err(format!("seed {twice} is listed twice"));
    }
    Ok(seeds)
}

/// One run of a sweep, its config resolved.
#[derive(Clone, Debug)]
pub struct PlannedRun {
    /// Name of the run's folders: the point's values and the seed (`lambda2_betacorr_seed0`).
    pub name: String,
    /// The grid point.
    pub point: Vec<Setting>,
    /// The resolved config the run trains with.
    pub config: RunConfig,
}

/// Crosses every axis value with every other and with every seed (seeds outermost, then the
/// axes in order, the last fastest), adds the `extra` points after the grid's within each seed,
/// and resolves each run's config: `base`, then the point, then the seed. Without axes the grid
/// is the base config alone, a point of its own only when there are no `extra` points. The first
/// invalid config fails the whole plan with its one-line error, as does a point listed twice.
pub fn plan(base: &[Override], axes: &[GridAxis], extra: &[Point], seeds: Option<&Seeds>) -> anyhow::Result<Vec<PlannedRun>> {
    let mut grid: Vec<Vec<&GridValue>> = vec![Vec::new()];
    for axis in axes {
        grid = grid.iter().flat_map(|p| axis.values.iter().map(move |v| p.iter().copied().chain([v]).collect())).collect();
    }
    let mut points: Vec<Vec<(&str, &GridValue)>> = match (axes.is_empty(), extra.is_empty()) {
        (true, false) => Vec::new(),
        _ => grid.iter().map(|p| axes.iter().map(|a| a.key.as_str()).zip(p.iter().copied()).collect()).collect(),
    };
    for point in extra {
        let settings: Vec<(&str, &GridValue)> = point.iter().map(|(k, v)| (k.as_str(), v)).collect();
        let same = |other: &Vec<(&str, &GridValue)>| {
            other.len() == settings.len() && settings.iter().all(|(k, v)| other.iter().any(|(ok, ov)| ok == k && ov.value == v.value))
        };
        if let Some(twin) = points.iter().find(|other| same(other)) {
            let origin = |p: &[(&str, &GridValue)]| p.first().map_or(String::new(), |(_, v)| v.origin.clone());
            anyhow::bail!("{}: this point is listed twice (also at {}); drop one", origin(&settings), origin(twin));
        }
        points.push(settings);
    }
    let seed_overrides: Vec<Option<Override>> = match seeds {
        Some(seeds) => seeds.seeds.iter().map(|&s| Some(Override::new("seed", toml::Value::Integer(s as i64), seeds.origin.clone()))).collect(),
        None => vec![None],
    };
    let mut runs: Vec<PlannedRun> = Vec::new();
    for seed in &seed_overrides {
        for point in &points {
            let mut overrides = base.to_vec();
            overrides.extend(point.iter().map(|(key, v)| Override::new(key, v.value.clone(), v.origin.clone())));
            overrides.extend(seed.iter().cloned());
            let resolved = config::load(None, &overrides)?;
            let point: Vec<Setting> = point.iter().map(|(key, v)| Setting { key: (*key).to_owned(), value: v.value.clone() }).collect();
            // Two points can clean to the same name ("a b" and "a-b"): number the later ones.
            let base_name = run_name(&point, resolved.run.seed);
            let mut name = base_name.clone();
            for n in 2.. {
                if !runs.iter().any(|r| r.name == name) {
                    break;
                }
                name = format!("{base_name}-{n}");
            }
            runs.push(PlannedRun { name, point, config: resolved.run });
        }
    }
    Ok(runs)
}

/// `d2q_Hopper-v5_seed0`, `lambda2_betacorr_seed0`: `algo` and `env` by their value, other keys
/// by their last part and value, characters other than letters, digits, `.`, `-` and `+`
/// replaced by `-`.
fn run_name(point: &[Setting], seed: u64) -> String {
    let clean = |s: &str| -> String {
        let s: String = s.chars().map(|c| if c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '+') { c } else { '-' }).collect();
        let mut out = String::new();
        for c in s.chars() {
            if !(c == '-' && out.ends_with('-')) {
                out.push(c);
            }
        }
        out.trim_matches('-').to_owned()
    };
    let mut parts: Vec<String> = point
        .iter()
        .map(|s| {
            let value = clean(&display_value(&s.value));
            match s.key.as_str() {
                "algo" | "env" => value,
                key => format!("{}{value}", clean(key.rsplit('.').next().unwrap_or(key))),
            }
        })
        .collect();
    parts.push(format!("seed{seed}"));
    parts.join("_")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_values_split_at_top_level_commas() {
        assert_eq!(split_values("0,1, 2,4"), ["0", "1", "2", "4"]);
        assert_eq!(split_values("[64, 64],[400,300]"), ["[64, 64]", "[400,300]"]);
        assert_eq!(split_values("\"a,b\",corr"), ["\"a,b\"", "corr"]);
        let axis = GridAxis::parse("agent.beta=corr,0,0.5").unwrap();
        assert_eq!(axis.key, "agent.beta");
        let values: Vec<toml::Value> = axis.values.iter().map(|v| v.value.clone()).collect();
        assert_eq!(values, [toml::Value::String("corr".into()), 0.into(), 0.5.into()]);
        assert_eq!(axis.values[2].origin, "--grid agent.beta=0.5");
    }

    #[test]
    fn bad_grid_arguments() {
        let err = GridAxis::parse("agent.lambda").unwrap_err().to_string();
        assert!(err.contains("expected KEY=V1,V2"), "{err}");
        let err = GridAxis::parse("agent.lambda=1,2,1").unwrap_err().to_string();
        assert_eq!(err, "--grid agent.lambda=1,2,1: the value 1 is listed twice");
        let err = GridAxis::parse("agent.lambda=").unwrap_err().to_string();
        assert!(err.contains("at least one value"), "{err}");
        let err = GridAxis::parse("seed=1,2").unwrap_err().to_string();
        assert!(err.contains("--seeds"), "{err}");
    }

    #[test]
    fn seeds_parse_as_ranges_and_lists() {
        assert_eq!(parse_seeds("0..5").unwrap(), [0, 1, 2, 3, 4]);
        assert_eq!(parse_seeds("3").unwrap(), [3]);
        assert_eq!(parse_seeds("0..2, 7").unwrap(), [0, 1, 7]);
        assert!(parse_seeds("5..2").unwrap_err().contains("empty"));
        assert!(parse_seeds("a").unwrap_err().contains("`a` is not a seed"));
        assert!(parse_seeds("0..3,1").unwrap_err().contains("seed 1 is listed twice"));
    }

    #[test]
    fn run_names_read_as_the_point() {
        let point = vec![
            Setting { key: "algo".into(), value: "d2q".into() },
            Setting { key: "env".into(), value: "gym:Hopper-v5".into() },
            Setting { key: "agent.lambda".into(), value: 2.into() },
            Setting { key: "agent.hidden".into(), value: toml::Value::Array(vec![64.into(), 64.into()]) },
        ];
        assert_eq!(run_name(&point, 3), "d2q_gym-Hopper-v5_lambda2_hidden64-64_seed3");
        assert_eq!(run_name(&[], 0), "seed0");
    }

    #[test]
    fn listed_points_without_a_grid_are_the_only_runs() {
        crate::link_plugins();
        let value = |v: toml::Value| GridValue { value: v, origin: "test".into() };
        let points =
            vec![vec![("algo".to_owned(), value("td3".into()))], vec![("algo".to_owned(), value("d2q".into())), ("agent.lambda".to_owned(), value(8.into()))]];
        let seeds = Seeds { seeds: vec![0, 1], origin: "test".into() };
        let names = |runs: Vec<PlannedRun>| runs.into_iter().map(|r| r.name).collect::<Vec<_>>();
        assert_eq!(names(plan(&[], &[], &points, Some(&seeds)).unwrap()), ["td3_seed0", "d2q_lambda8_seed0", "td3_seed1", "d2q_lambda8_seed1"], "no base run");
        assert_eq!(names(plan(&[], &[], &[], Some(&seeds)).unwrap()), ["seed0", "seed1"], "without points the base is the grid's one point");
        let twice = vec![points[0].clone(), points[0].clone()];
        assert!(plan(&[], &[], &twice, None).unwrap_err().to_string().contains("this point is listed twice"));
    }
}
