//! ROS 2 command-line arguments (`--ros-args ...`), as `ros2 run` and launch files pass them.
//!
//! Understood: `-p NAME:=VALUE` / `--param`, `--params-file FILE` (the ROS 2 YAML parameter
//! format, as `ros2 param dump` writes it), `-r FROM:=TO` / `--remap` (with `__node` and
//! `__ns`), and `-e`/`--enclave` (accepted and ignored: no security). Each parameter becomes
//! a value for the runtime config key of the same dotted name ([`super::params`]), which the
//! command line applies in the order given, after the config file and `--set`. Anything else is an error that
//! names it, so a typo does not silently run the node with other settings.

use std::path::Path;

use serde_norway::Value;

use crate::error::{Error, Result};

use super::params::{is_parameter, USE_SIM_TIME};

/// What `--ros-args` said.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RosArgs {
    /// Config keys and values from `-p` and `--params-file`, in order.
    pub sets: Vec<(String, Value)>,
    /// Topic remaps `from:=to`.
    pub remaps: Vec<String>,
    /// `-r __node:=NAME`.
    pub name: Option<String>,
    /// `-r __ns:=NAMESPACE`.
    pub namespace: Option<String>,
}

/// Parses the arguments after `--ros-args` (up to a `--`). `node_name` and `namespace` are
/// the node's name before `__node`/`__ns`; they pick the sections of a parameters file.
pub fn parse_ros_args(args: &[String], node_name: &str, namespace: &str) -> Result<RosArgs> {
    let mut out = RosArgs::default();
    // Parameter files name the node, so they are read once the name is known.
    let mut items: Vec<Item> = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = |flag: &str| {
            it.next()
                .cloned()
                .ok_or_else(|| Error::Config(format!("--ros-args {flag}: value missing")))
        };
        match a.as_str() {
            "--" => break,
            "--ros-args" => {}
            "-p" | "--param" => items.push(Item::Param(value(a)?)),
            "--params-file" => items.push(Item::File(value(a)?)),
            "-r" | "--remap" => {
                let rule = value(a)?;
                let (from, to) = rule.split_once(":=").ok_or_else(|| {
                    Error::Config(format!("--ros-args -r `{rule}`: expected FROM:=TO"))
                })?;
                match from {
                    "__node" | "__name" => out.name = Some(to.to_string()),
                    "__ns" => out.namespace = Some(to.to_string()),
                    _ => out.remaps.push(rule),
                }
            }
            "-e" | "--enclave" => {
                value(a)?;
            }
            other => {
                return Err(Error::Config(format!(
                    "--ros-args: `{other}` is not supported (owas takes -p, --params-file, -r \
                     and -e; logging is set with OWAS_LOG)"
                )))
            }
        }
    }
    let name = out.name.as_deref().unwrap_or(node_name).to_string();
    let ns = out.namespace.as_deref().unwrap_or(namespace).to_string();
    for item in items {
        match item {
            Item::Param(p) => {
                let (key, text) = p.split_once(":=").ok_or_else(|| {
                    Error::Config(format!("--ros-args -p `{p}`: expected NAME:=VALUE"))
                })?;
                let v: Value = serde_norway::from_str(text).map_err(|e| {
                    Error::Config(format!("--ros-args -p {key}: the value is not YAML: {e}"))
                })?;
                out.sets.push(param_override(key, v)?);
            }
            Item::File(f) => out.sets.extend(params_file(Path::new(&f), &name, &ns)?),
        }
    }
    Ok(out)
}

enum Item {
    Param(String),
    File(String),
}

/// The config key and value a parameter stands for.
fn param_override(name: &str, value: Value) -> Result<(String, Value)> {
    if !is_parameter(name) {
        return Err(Error::Config(format!(
            "`{name}` is not a parameter of the owas node (see `ros2 param list` or the \
             runtime config's pipeline, novelty, cluster and node sections)"
        )));
    }
    let key = if name == USE_SIM_TIME {
        "node.use_sim_time".to_string()
    } else {
        name.to_string()
    };
    // `node.remap` is a string array of from:=to rules as a parameter, a mapping in the config.
    let value = match (key.as_str(), value) {
        ("node.remap", Value::Sequence(rules)) => {
            let mut m = serde_norway::Mapping::new();
            for r in rules {
                let s = r.as_str().unwrap_or_default();
                let (from, to) = s.split_once(":=").ok_or_else(|| {
                    Error::Config(format!("node.remap rule `{s}`: expected FROM:=TO"))
                })?;
                m.insert(Value::from(from), Value::from(to));
            }
            Value::Mapping(m)
        }
        (_, v) => v,
    };
    Ok((key, value))
}

/// The config keys and values of a ROS 2 parameters file for the node `name` in `ns`: the sections under
/// `/**`, `**`, `/**/NAME`, `NAME`, `/NAME` or `NS/NAME`, each a `ros__parameters` mapping
/// (nested mappings join into dotted names).
pub fn params_file(path: &Path, name: &str, ns: &str) -> Result<Vec<(String, Value)>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::Config(format!("parameters file {}: {e}", path.display())))?;
    params_text(&text, &path.display().to_string(), name, ns)
}

/// [`params_file`] on text (`origin` names it in errors).
pub fn params_text(text: &str, origin: &str, name: &str, ns: &str) -> Result<Vec<(String, Value)>> {
    let root: Value = serde_norway::from_str(text)
        .map_err(|e| Error::Config(format!("parameters file {origin}: not YAML: {e}")))?;
    let Value::Mapping(nodes) = root else {
        return Err(Error::Config(format!(
            "parameters file {origin}: expected a mapping of node names"
        )));
    };
    let ns = ns.trim_end_matches('/');
    let fqn = format!("{ns}/{name}");
    let matches = |k: &str| {
        k == "/**"
            || k == "**"
            || k == name
            || k == fqn
            || k == format!("/**/{name}")
            || (ns.is_empty() && k == format!("/{name}"))
    };
    let mut out = Vec::new();
    for (k, v) in nodes {
        let k = k.as_str().unwrap_or_default();
        if !matches(k) {
            continue;
        }
        let params = v.get("ros__parameters").ok_or_else(|| {
            Error::Config(format!(
                "parameters file {origin}: `{k}` has no ros__parameters"
            ))
        })?;
        let mut leaves = Vec::new();
        leaves_of("", params, &mut leaves);
        for (key, value) in leaves {
            out.push(
                param_override(&key, value)
                    .map_err(|e| Error::Config(format!("parameters file {origin}: {e}")))?,
            );
        }
    }
    Ok(out)
}

fn leaves_of(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Mapping(m) => {
            for (k, v) in m {
                let k = match k {
                    Value::String(s) => s.clone(),
                    other => serde_norway::to_string(other)
                        .unwrap_or_default()
                        .trim()
                        .to_string(),
                };
                let p = if prefix.is_empty() {
                    k
                } else {
                    format!("{prefix}.{k}")
                };
                leaves_of(&p, v, out);
            }
        }
        _ => out.push((prefix.to_string(), v.clone())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(s: &str) -> Vec<String> {
        s.split_whitespace().map(str::to_string).collect()
    }

    fn text(sets: &[(String, Value)]) -> Vec<String> {
        sets.iter()
            .map(|(k, v)| format!("{k}={}", serde_norway::to_string(v).unwrap().trim()))
            .collect()
    }

    #[test]
    fn params_remaps_and_names() {
        let r = parse_ros_args(
            &args("-p pipeline.hop:=5 -p use_sim_time:=true -r __node:=cam_owas -r __ns:=/r1 -r /owas/skeleton:=/body"),
            "owas",
            "/",
        )
        .unwrap();
        let sets = text(&r.sets);
        assert_eq!(sets, ["pipeline.hop=5", "node.use_sim_time=true"]);
        assert_eq!(r.name.as_deref(), Some("cam_owas"));
        assert_eq!(r.namespace.as_deref(), Some("/r1"));
        assert_eq!(r.remaps, ["/owas/skeleton:=/body"]);
    }

    #[test]
    fn unknown_parameter_and_flag_are_errors() {
        let e = parse_ros_args(&args("-p pipeline.hopp:=5"), "owas", "/").unwrap_err();
        assert!(e.to_string().contains("pipeline.hopp"), "{e}");
        let e = parse_ros_args(&args("--log-level debug"), "owas", "/").unwrap_err();
        assert!(e.to_string().contains("--log-level"), "{e}");
        let e = parse_ros_args(&args("-p pipeline.hop"), "owas", "/").unwrap_err();
        assert!(e.to_string().contains("NAME:=VALUE"), "{e}");
    }

    #[test]
    fn params_file_sections_by_node() {
        let yaml = "\
/**:
  ros__parameters:
    use_sim_time: true
/r1/owas:
  ros__parameters:
    novelty:
      threshold: 0.25
    pipeline.smoothing.min_frames: 4
    node:
      remap: [\"/a:=/b\"]
/other:
  ros__parameters:
    pipeline:
      hop: 99
";
        let sets = text(&params_text(yaml, "t.yaml", "owas", "/r1").unwrap());
        assert_eq!(sets.len(), 4, "{sets:?}");
        assert!(sets.contains(&"node.use_sim_time=true".to_string()));
        assert!(sets.contains(&"novelty.threshold=0.25".to_string()));
        assert!(sets.contains(&"pipeline.smoothing.min_frames=4".to_string()));
        assert!(sets
            .iter()
            .any(|s| s.starts_with("node.remap=") && s.contains("/b")));
        assert!(!sets.iter().any(|s| s.contains("99")));
        let e = params_text("/owas:\n  params: {}\n", "t.yaml", "owas", "/").unwrap_err();
        assert!(e.to_string().contains("ros__parameters"), "{e}");
    }
}
