//! Reading the file `d2q sweep` starts from: any config file, optionally with a `[sweep]` table
//! that names the seeds and the grid.
//!
//! ```toml
//! steps = 1000000          # every key of a config file: the base config of every run
//! eval_every = 5000
//!
//! [sweep]
//! seeds = "0..5"           # or a list: [0, 1, 2, 3, 4]
//!
//! [sweep.grid]             # one axis per key, in the order they vary (the last fastest)
//! algo = ["d2q", "td3", "ddpg"]
//! env = ["Hopper-v5", "Walker2d-v5"]
//! agent.lambda = [0, 1, 2, 4]
//!
//! [[sweep.points]]         # points added to the grid's, for designs that are not a product:
//! agent.lambda = 2         # each sets its own keys (here D2Q without the control variate)
//! agent.beta = "zero"
//!
//! [[sweep.points]]
//! algo = "td3"             # a baseline beside the grid
//! ```
//!
//! The base config becomes one [`Override`] per key, each remembering its file and line, so a bad
//! key in any run's config is reported at its line, as `d2q train` reports it.

use std::path::Path;

use d2q_framework::config::Override;

use crate::sweep_plan::{self, GridAxis, GridValue, Seeds};

/// A sweep file, split into the base config, the grid and the seeds.
#[derive(Debug, Default)]
pub struct SweepFile {
    /// Every key outside `[sweep]`, as overrides in file order.
    pub base: Vec<Override>,
    /// The axes of `[sweep.grid]`, in file order.
    pub grid: Vec<GridAxis>,
    /// `[sweep] seeds`, if set.
    pub seeds: Option<Seeds>,
    /// The points of `[[sweep.points]]`, in file order: each its keys and values.
    pub points: Vec<Point>,
}

/// One `[[sweep.points]]` entry: its dotted keys with their values, in file order.
pub type Point = Vec<(String, GridValue)>;

/// A key path, its value and the 1-based line of its key.
type Leaf = (String, toml::Value, usize);

/// Reads `path`; errors name the file and line.
pub fn read(path: &Path) -> anyhow::Result<SweepFile> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|err| match err.kind() {
        std::io::ErrorKind::NotFound => anyhow::anyhow!("config file {file} not found (configs/ has examples)"),
        _ => anyhow::anyhow!("cannot read config file {file}: {err}"),
    })?;
    let mut table: toml::Table = toml::from_str(&text).map_err(|err| {
        let at = err.span().map(|span| line_column(&text, span.start)).unwrap_or_default();
        anyhow::anyhow!("{file}{at}: invalid TOML: {}", err.message().trim())
    })?;
    let doc = toml_edit::Document::parse(text.clone()).map_err(|err| anyhow::anyhow!("{file}: invalid TOML: {}", err.message().trim()))?;
    let sweep = table.remove("sweep");
    let mut leaves = Vec::new();
    flatten(doc.as_table(), &table, "", &text, &mut leaves);
    let mut out = SweepFile {
        base: leaves.into_iter().map(|(key, value, line)| Override::new(&key, value, format!("{file}:{line}: `{key}`"))).collect(),
        ..SweepFile::default()
    };
    let Some(sweep) = sweep else { return Ok(out) };
    let sweep_line = line_of(&doc, &text, "sweep");
    let toml::Value::Table(sweep) = sweep else {
        anyhow::bail!("{file}:{sweep_line}: `sweep` must be a table: [sweep] with `seeds` and [sweep.grid]");
    };
    let sweep_doc = doc.get("sweep").and_then(|item| item.as_table_like()).expect("toml and toml_edit agree on tables");
    for (key, value) in &sweep {
        let line = line_of(&doc, &text, &format!("sweep.{key}"));
        match (key.as_str(), value) {
            ("seeds", value) => {
                let origin = format!("{file}:{line}: `sweep.seeds`");
                let seeds = match value {
                    toml::Value::String(s) => sweep_plan::parse_seeds(s).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?,
                    toml::Value::Array(items) => items
                        .iter()
                        .map(|v| v.as_integer().and_then(|n| u64::try_from(n).ok()))
                        .collect::<Option<Vec<u64>>>()
                        .filter(|s| !s.is_empty())
                        .ok_or_else(|| anyhow::anyhow!("{origin}: expected a non-empty list of non-negative integers, or a range like \"0..5\""))?,
                    _ => anyhow::bail!("{origin}: expected a range like \"0..5\" or a list like [0, 1, 2]"),
                };
                out.seeds = Some(Seeds { seeds, origin });
            }
            ("grid", toml::Value::Table(grid)) => {
                let grid_doc = sweep_doc.get("grid").and_then(|item| item.as_table_like()).expect("toml and toml_edit agree on tables");
                let mut axes = Vec::new();
                flatten(grid_doc, grid, "", &text, &mut axes);
                for (key, values, line) in axes {
                    let toml::Value::Array(values) = values else {
                        anyhow::bail!("{file}:{line}: `sweep.grid.{key}`: a grid axis is a list of values, like {key} = [0, 1, 2]");
                    };
                    let values = values
                        .into_iter()
                        .map(|value| {
                            let origin = format!("{file}:{line}: `{key}` = {}", crate::manifest::display_value(&value));
                            GridValue { value, origin }
                        })
                        .collect();
                    out.grid.push(GridAxis::new(&key, values, &format!("{file}:{line}: `sweep.grid.{key}`"))?);
                }
            }
            ("grid", _) => anyhow::bail!("{file}:{line}: `sweep.grid` must be a table: [sweep.grid] with one list of values per key"),
            ("points", toml::Value::Array(points)) => {
                let docs = sweep_doc.get("points").expect("toml and toml_edit agree on keys");
                for (i, point) in points.iter().enumerate() {
                    let what = format!("{file}:{line}: `sweep.points` entry {}", i + 1);
                    let (toml::Value::Table(table), Some(doc)) = (point, point_doc(docs, i)) else {
                        anyhow::bail!("{what}: a point is a table of keys and values, like [[sweep.points]] with agent.lambda = 2");
                    };
                    let mut leaves = Vec::new();
                    flatten(doc, table, "", &text, &mut leaves);
                    anyhow::ensure!(!leaves.is_empty(), "{what}: a point sets at least one key");
                    let point = leaves
                        .into_iter()
                        .map(|(key, value, line)| {
                            anyhow::ensure!(key != "seed", "{file}:{line}: `seed` in a point: seeds are not a grid axis; give them with `seeds` in [sweep]");
                            let origin = format!("{file}:{line}: `{key}` = {}", crate::manifest::display_value(&value));
                            Ok((key, GridValue { value, origin }))
                        })
                        .collect::<anyhow::Result<Point>>()?;
                    out.points.push(point);
                }
            }
            ("points", _) => anyhow::bail!("{file}:{line}: `sweep.points` must be a list of tables: one [[sweep.points]] per point"),
            (other, _) => anyhow::bail!("{file}:{line}: `sweep.{other}`: unknown sweep key, expected `seeds`, `grid` or `points`"),
        }
    }
    Ok(out)
}

/// The `i`th point of `sweep.points` as toml_edit keeps it: a `[[sweep.points]]` table or an
/// inline table of `points = [{ ... }]`.
fn point_doc(item: &toml_edit::Item, i: usize) -> Option<&dyn toml_edit::TableLike> {
    match item {
        toml_edit::Item::ArrayOfTables(tables) => tables.get(i).map(|t| t as &dyn toml_edit::TableLike),
        _ => item.as_array()?.get(i)?.as_inline_table().map(|t| t as &dyn toml_edit::TableLike),
    }
}

/// Every non-table value under `table` as a dotted key path, in the order of the file (read from
/// `doc`, which keeps it), with its line.
fn flatten(doc: &dyn toml_edit::TableLike, table: &toml::Table, prefix: &str, text: &str, out: &mut Vec<Leaf>) {
    for (key, item) in doc.iter() {
        let Some(value) = table.get(key) else { continue };
        let path = format!("{prefix}{key}");
        match (item.as_table_like(), value) {
            (Some(inner), toml::Value::Table(inner_table)) => flatten(inner, inner_table, &format!("{path}."), text, out),
            _ => {
                let line = doc.get_key_value(key).and_then(|(k, _)| k.span()).map_or(0, |span| line_column_parts(text, span.start).0);
                out.push((path, value.clone(), line));
            }
        }
    }
}

/// Line of the key at a dotted path (of the first table in it that exists), 0 if unknown.
fn line_of(doc: &toml_edit::Document<String>, text: &str, path: &str) -> usize {
    let mut table: &dyn toml_edit::TableLike = doc.as_table();
    let mut line = 0;
    for part in path.split('.') {
        let Some((key, item)) = table.get_key_value(part) else { break };
        if let Some(span) = key.span() {
            line = line_column_parts(text, span.start).0;
        }
        match item.as_table_like() {
            Some(inner) => table = inner,
            None => break,
        }
    }
    line
}

fn line_column_parts(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset];
    (before.matches('\n').count() + 1, before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1)
}

fn line_column(text: &str, offset: usize) -> String {
    let (line, column) = line_column_parts(text, offset);
    format!(":{line}:{column}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_text(text: &str) -> anyhow::Result<SweepFile> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.toml");
        std::fs::write(&path, text).unwrap();
        read(&path).map_err(|e| anyhow::anyhow!("{}", e.to_string().replace(&path.display().to_string(), "s.toml")))
    }

    #[test]
    fn splits_the_base_config_grid_and_seeds_with_their_lines() {
        let text =
            "steps = 300\n\n[agent]\nhidden = [16, 16]\n\n[sweep]\nseeds = \"0..2\"\n\n[sweep.grid]\nalgo = [\"d2q\", \"td3\"]\nagent.lambda = [0, 1.5]\n";
        let file = read_text(text).unwrap();
        let base: Vec<(&str, &str)> = file.base.iter().map(|o| (o.key.as_str(), o.origin.as_str())).collect();
        assert_eq!(base.len(), 2);
        assert_eq!(base[0].0, "steps");
        assert!(base[0].1.ends_with("s.toml:1: `steps`"), "{}", base[0].1);
        assert!(base[1].1.ends_with("s.toml:4: `agent.hidden`"), "{}", base[1].1);
        assert_eq!(file.seeds.unwrap().seeds, [0, 1]);
        let axes: Vec<(&str, usize)> = file.grid.iter().map(|a| (a.key.as_str(), a.values.len())).collect();
        assert_eq!(axes, [("algo", 2), ("agent.lambda", 2)], "file order");
        assert!(file.grid[1].values[1].origin.ends_with("s.toml:11: `agent.lambda` = 1.5"), "{}", file.grid[1].values[1].origin);
    }

    #[test]
    fn points_keep_their_keys_values_and_lines_in_file_order() {
        let text = "[sweep.grid]\nagent.lambda = [0, 8]\n\n[[sweep.points]]\nagent.lambda = 2\nagent.beta = \"zero\"\n\n[[sweep.points]]\nalgo = \"td3\"\n";
        let file = read_text(text).unwrap();
        let points: Vec<Vec<(&str, String)>> =
            file.points.iter().map(|p| p.iter().map(|(k, v)| (k.as_str(), crate::manifest::display_value(&v.value))).collect()).collect();
        assert_eq!(points, [vec![("agent.lambda", "2".to_owned()), ("agent.beta", "zero".to_owned())], vec![("algo", "td3".to_owned())]]);
        assert!(file.points[0][1].1.origin.ends_with("s.toml:6: `agent.beta` = zero"), "{}", file.points[0][1].1.origin);
        // The inline form reads the same.
        let inline = read_text("[sweep]\npoints = [{ agent = { lambda = 2 } }, { algo = \"td3\" }]\n").unwrap();
        assert_eq!(inline.points.len(), 2);
        assert_eq!(inline.points[0][0].0, "agent.lambda");
        let err = read_text("[sweep]\npoints = [3]\n").unwrap_err().to_string();
        assert!(err.starts_with("s.toml:2: `sweep.points` entry 1: a point is a table"), "{err}");
        let err = read_text("[[sweep.points]]\nseed = 3\n").unwrap_err().to_string();
        assert!(err.starts_with("s.toml:2: `seed` in a point"), "{err}");
        let err = read_text("[sweep]\npoints = \"td3\"\n").unwrap_err().to_string();
        assert!(err.contains("`sweep.points` must be a list of tables"), "{err}");
    }

    #[test]
    fn a_plain_config_file_has_no_grid() {
        let file = read_text("algo = \"td3\"\n").unwrap();
        assert_eq!((file.base.len(), file.grid.len(), file.seeds.is_none()), (1, 0, true));
    }

    #[test]
    fn bad_sweep_tables_name_their_line() {
        let err = read_text("[sweep]\nseed = [0]\n").unwrap_err().to_string();
        assert_eq!(err, "s.toml:2: `sweep.seed`: unknown sweep key, expected `seeds`, `grid` or `points`");
        let err = read_text("[sweep.grid]\nalgo = \"td3\"\n").unwrap_err().to_string();
        assert!(err.starts_with("s.toml:2: `sweep.grid.algo`: a grid axis is a list"), "{err}");
        let err = read_text("[sweep]\nseeds = [-1]\n").unwrap_err().to_string();
        assert!(err.starts_with("s.toml:2: `sweep.seeds`: expected a non-empty list"), "{err}");
        let err = read_text("steps = = 3\n").unwrap_err().to_string();
        assert!(err.starts_with("s.toml:1:") && err.contains("invalid TOML"), "{err}");
    }
}
