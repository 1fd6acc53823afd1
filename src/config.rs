//! Learner parameters from the text of a TOML file (feature `toml`): the one reader that
//! `lsogp-service --config`, `lsogp-bench fit --base` and `lsogp-bench replay --config` share.
//!
//! It is strict where a typo would otherwise pass in silence. The keys are [`Params`]' fields
//! in kebab case (`r-max`, `noise-std`); a key that is neither one of them nor one of the
//! caller's own (the service's `journal`, `journal-fsync`) is refused with its line and the
//! closest valid key ("line 3: unknown key `r_max`; did you mean `r-max`?"). A value of the
//! wrong type is refused naming its key and line. Missing keys keep [`Params::new`]'s
//! defaults, and the dimensions may come from the data: a file without `input-dim` and
//! `output-dim` takes the caller's, and one whose dimensions disagree with them is refused.
//! The parameters come back unchecked ([`Params::check`] names the TOML key of a value out of
//! range, in the same spelling).
//!
//! No I/O: the caller reads the file.

use serde::Deserialize;
use thiserror::Error;

use crate::Params;

/// Why [`params_from_toml`] refused a configuration.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The text is not TOML (the parser's message, with the line and column).
    #[error("{0}")]
    Syntax(String),
    /// A key that is no parameter (nor one of the caller's keys).
    #[error("{}unknown key `{key}`{}", at(*line), suggest(suggestion))]
    UnknownKey {
        /// The key as written.
        key: String,
        /// Its line, from 1 (0: not found in the text, e.g. a key inside a table).
        line: usize,
        /// The closest valid key, if one is close.
        suggestion: Option<String>,
    },
    /// A key whose value does not have the parameter's type.
    #[error("{}`{key}`: {message}", at(*line))]
    Value {
        /// The key.
        key: String,
        /// Its line, from 1 (0: not found).
        line: usize,
        /// What is wrong with the value.
        message: String,
    },
    /// The configuration's dimensions are not the data's.
    #[error(
        "the configuration is for {config_dims:?} (input-dim, output-dim), the data has {data_dims:?}"
    )]
    Dimensions {
        /// `(input-dim, output-dim)` of the configuration.
        config_dims: (usize, usize),
        /// `(d_x, d_y)` of the data.
        data_dims: (usize, usize),
    },
}

fn at(line: usize) -> String {
    if line > 0 {
        format!("line {line}: ")
    } else {
        String::new()
    }
}

fn suggest(s: &Option<String>) -> String {
    s.as_ref()
        .map_or_else(String::new, |k| format!("; did you mean `{k}`?"))
}

/// What [`params_from_toml`] read.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct FromToml {
    /// The parameters, unchecked: the file's values, [`Params::new`]'s for the keys it leaves
    /// out.
    pub params: Params,
    /// The caller's own keys that the file gives, with their values.
    pub extra: toml::Table,
    /// The parameter keys the file gives.
    pub given: Vec<String>,
}

/// The keys of [`Params`], in kebab case, in declaration order.
pub fn param_keys() -> Vec<String> {
    toml::Table::try_from(Params::default())
        .map(|t| t.keys().cloned().collect())
        .unwrap_or_default()
}

/// Read learner parameters from TOML `text` (see the module docs). `extra_keys` are the
/// caller's own keys, handed back in [`FromToml::extra`]; `dims`, the data's `(d_x, d_y)`,
/// fills in the dimensions a file leaves out and refuses a file whose dimensions differ.
pub fn params_from_toml(
    text: &str,
    extra_keys: &[&str],
    dims: Option<(usize, usize)>,
) -> Result<FromToml, ConfigError> {
    let table: toml::Table =
        toml::from_str(text).map_err(|e| ConfigError::Syntax(e.to_string()))?;
    let keys = param_keys();
    let (mut params_table, mut extra) = (toml::Table::new(), toml::Table::new());
    for (k, v) in table {
        if extra_keys.contains(&k.as_str()) {
            extra.insert(k, v);
        } else if keys.contains(&k) {
            params_table.insert(k, v);
        } else {
            let candidates = keys
                .iter()
                .map(String::as_str)
                .chain(extra_keys.iter().copied());
            return Err(ConfigError::UnknownKey {
                line: line_of(text, &k),
                suggestion: closest(&k, candidates),
                key: k,
            });
        }
    }
    let given: Vec<String> = params_table.keys().cloned().collect();
    if let Some((dx, dy)) = dims {
        let set = |t: &mut toml::Table, k: &str, v: usize| {
            t.entry(k).or_insert(toml::Value::Integer(v as i64));
        };
        set(&mut params_table, "input-dim", dx);
        set(&mut params_table, "output-dim", dy);
    }
    let params = match Params::deserialize(toml::Value::Table(params_table.clone())) {
        Ok(p) => p,
        Err(e) => return Err(value_error(text, &params_table, e.to_string())),
    };
    if let Some(data_dims) = dims {
        let config_dims = (params.input_dim, params.output_dim);
        if config_dims != data_dims {
            return Err(ConfigError::Dimensions {
                config_dims,
                data_dims,
            });
        }
    }
    Ok(FromToml {
        params,
        extra,
        given,
    })
}

/// The key whose value made the whole table fail to deserialize: the first that fails alone
/// (the others take their defaults then).
fn value_error(text: &str, table: &toml::Table, whole: String) -> ConfigError {
    for (k, v) in table {
        let mut one = toml::Table::new();
        one.insert(k.clone(), v.clone());
        if let Err(e) = Params::deserialize(toml::Value::Table(one)) {
            return ConfigError::Value {
                key: k.clone(),
                line: line_of(text, k),
                message: e.to_string().trim().to_string(),
            };
        }
    }
    ConfigError::Syntax(whole)
}

/// The line (from 1) where top-level `key` is set or its table begins; 0 if none is found.
fn line_of(text: &str, key: &str) -> usize {
    let quoted = format!("\"{key}\"");
    text.lines()
        .position(|l| {
            let l = l.trim_start();
            let l = l.strip_prefix('[').map_or(l, str::trim_start);
            let rest = l
                .strip_prefix(key)
                .or_else(|| l.strip_prefix(quoted.as_str()));
            rest.is_some_and(|r| {
                let r = r.trim_start();
                r.starts_with('=') || r.starts_with('.') || r.starts_with(']')
            })
        })
        .map_or(0, |i| i + 1)
}

/// The candidate nearest to `key` by edit distance (`_` and `-` alike), if it is near: at most
/// a third of the key's length away, and at least 2.
fn closest<'a>(key: &str, candidates: impl Iterator<Item = &'a str>) -> Option<String> {
    let norm = key.replace('_', "-").to_lowercase();
    let limit = (norm.chars().count() / 3).max(2);
    candidates
        .map(|c| (edit_distance(&norm, c), c))
        .filter(|&(d, _)| d <= limit)
        .min_by_key(|&(d, _)| d)
        .map(|(_, c)| c.to_string())
}

/// Levenshtein distance between `a` and `b`, by characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let next = (diag + usize::from(ca != cb))
                .min(row[j] + 1)
                .min(row[j + 1] + 1);
            diag = row[j + 1];
            row[j + 1] = next;
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    #[test]
    fn a_typo_is_refused_with_its_line_and_the_closest_key() {
        let e = params_from_toml("nu = 0.1\nr_max = 400\n", &[], None).unwrap_err();
        assert_eq!(
            e,
            ConfigError::UnknownKey {
                key: "r_max".into(),
                line: 2,
                suggestion: Some("r-max".into())
            }
        );
        assert_eq!(
            e.to_string(),
            "line 2: unknown key `r_max`; did you mean `r-max`?"
        );
        let e = params_from_toml("nosie-std = [0.5]", &[], None).unwrap_err();
        assert!(e.to_string().contains("did you mean `noise-std`?"), "{e}");
        // The caller's own keys are suggested too, and nothing for a key far from all.
        let e = params_from_toml("jurnal = \"/j\"", &["journal"], None).unwrap_err();
        assert!(e.to_string().ends_with("did you mean `journal`?"), "{e}");
        let e = params_from_toml("completely-unrelated = 1", &[], None).unwrap_err();
        assert_eq!(e.to_string(), "line 1: unknown key `completely-unrelated`");
    }

    #[test]
    fn a_value_of_the_wrong_type_names_its_key_and_line() {
        let e = params_from_toml("nu = 0.1\n\nr-max = \"many\"\n", &[], None).unwrap_err();
        match e {
            ConfigError::Value { key, line, .. } => assert_eq!((key.as_str(), line), ("r-max", 3)),
            e => panic!("{e:?}"),
        }
        let e = params_from_toml("topology = \"forest\"", &[], None).unwrap_err();
        assert!(e.to_string().starts_with("line 1: `topology`: "), "{e}");
        assert!(matches!(
            params_from_toml("r-max = ", &[], None),
            Err(ConfigError::Syntax(_))
        ));
    }

    #[test]
    fn dimensions_come_from_the_data_unless_given_and_must_agree() {
        let r = params_from_toml("min-residual = 1e-9", &[], Some((3, 2))).unwrap();
        assert_eq!((r.params.input_dim, r.params.output_dim), (3, 2));
        assert_eq!(r.params.min_residual, 1e-9);
        assert_eq!(r.given, ["min-residual"]);
        let e = params_from_toml("input-dim = 1\noutput-dim = 1", &[], Some((3, 2))).unwrap_err();
        assert_eq!(
            e,
            ConfigError::Dimensions {
                config_dims: (1, 1),
                data_dims: (3, 2)
            }
        );
        // Without data, a file without dimensions keeps the defaults' (checked later).
        let r = params_from_toml("", &[], None).unwrap();
        assert_eq!(r.params, Params::default());
    }

    #[test]
    fn the_callers_keys_come_back_and_every_param_key_is_read() {
        let p = Params::arm();
        let mut text = toml::to_string(&p).unwrap();
        text.push_str("journal = \"/j\"\n");
        let r = params_from_toml(&text, &["journal", "journal-fsync"], None).unwrap();
        assert_eq!(r.params, p);
        assert_eq!(r.extra.get("journal").and_then(|v| v.as_str()), Some("/j"));
        assert_eq!(r.given, param_keys());
        assert!(param_keys().contains(&"max-basis-points".to_string()));
    }

    #[test]
    fn lines_are_found_for_plain_quoted_and_table_keys() {
        let text = "# r-max = 1\nnu = 1\n  \"r-max\" = 2\n[precision]\nisotropic = 1.0\n";
        assert_eq!(line_of(text, "nu"), 2);
        assert_eq!(line_of(text, "r-max"), 3);
        assert_eq!(line_of(text, "precision"), 4);
        assert_eq!(line_of(text, "absent"), 0);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "abc"), 3);
    }
}
