//! A `--config` against the restored snapshot's parameters: refused when they differ (each
//! differing key named), unless the operator says which wins.

use lsogp::{Lsogp, Params, ValidParams};

/// What to do when `--config` and the restored snapshot disagree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum OnMismatch {
    /// Refuse to start, naming each differing key (the default).
    #[default]
    Refuse,
    /// The configuration wins (`--config-wins`): the model is rebuilt under it from the
    /// reservoir of raw samples the snapshot kept, and the streams' progress is kept.
    ConfigWins,
    /// The snapshot wins (`--snapshot-wins`): its parameters stay, with a warning.
    SnapshotWins,
}

/// The snapshot's parameters differ from `--config`'s.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "the snapshot was saved with other learner parameters than --config gives: {}; start with \
     --config-wins to rebuild the model under the configuration from the snapshot's reservoir, \
     or --snapshot-wins to keep the snapshot's",
    .differences.join("; ")
)]
#[non_exhaustive]
pub struct ConfigMismatch {
    /// `key: snapshot VALUE, config VALUE` per differing key.
    pub differences: Vec<String>,
}

/// The keys whose values differ between the snapshot's parameters and the configuration's,
/// as `key: snapshot A, config B` (TOML names). A fitted snapshot's fitted keys (precision,
/// signal variance, noise) are not compared: a fit is meant to change them.
pub(crate) fn differences(saved: &Params, config: &Params, fitted: bool) -> Vec<String> {
    let json = |p: &Params| serde_json::to_value(p).unwrap_or_default();
    let (a, b) = (json(saved), json(config));
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return Vec::new();
    };
    let fitted_keys = ["precision", "signal-var", "noise-std"];
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .filter(|k| !(fitted && fitted_keys.contains(&k.as_str())))
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            let show = |v: Option<&serde_json::Value>| v.map_or("none".into(), |v| v.to_string());
            format!(
                "{k}: snapshot {}, config {}",
                show(a.get(k)),
                show(b.get(k))
            )
        })
        .collect()
}

/// Settle a restored snapshot against the configuration: `policy` is `None` when the
/// parameters came from a preset (the snapshot's stay, with a warning when the memory budget
/// differs). Returns whether the model was rebuilt under the configuration.
pub(crate) fn reconcile(
    r: &mut crate::snapshot::Restored,
    config: &ValidParams,
    policy: Option<OnMismatch>,
    reservoir: &crate::refit::Reservoir,
) -> Result<bool, ConfigMismatch> {
    let Some(policy) = policy else {
        let (saved, asked) = (
            r.model.params().params().max_basis_points,
            config.params().max_basis_points,
        );
        if saved != asked {
            tracing::warn!(
                snapshot = saved,
                configured = asked,
                "the restored model keeps the memory budget (max-basis-points) it was saved with, not the configured one"
            );
        }
        return Ok(false);
    };
    let d = differences(r.model.params().params(), config.params(), r.fitted);
    if d.is_empty() {
        return Ok(false);
    }
    match policy {
        OnMismatch::Refuse => Err(ConfigMismatch { differences: d }),
        OnMismatch::SnapshotWins => {
            tracing::warn!(differences = ?d, "--snapshot-wins: the snapshot's parameters stay, not --config's");
            Ok(false)
        }
        OnMismatch::ConfigWins => {
            let rows = reservoir.view().rows();
            r.model = rebuilt(config.clone(), &rows);
            r.fitted = false;
            tracing::warn!(
                differences = ?d,
                rows = rows.len() / (config.input_dim() + config.output_dim()).max(1),
                "--config-wins: the model was rebuilt under --config from the snapshot's reservoir"
            );
            Ok(true)
        }
    }
}

/// A model under `params` that has learned `rows` (`d_x + d_y` values each, the reservoir's).
pub(crate) fn rebuilt(params: ValidParams, rows: &[f64]) -> Lsogp {
    let (dx, dy) = (params.input_dim(), params.output_dim());
    let mut m = Lsogp::new(params);
    for row in rows.chunks_exact(dx + dy) {
        let (x, y) = row.split_at(dx);
        let _ = m.learn(x, y);
    }
    m
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    #[test]
    fn each_differing_key_is_named_with_both_values() {
        let a = Params::arm();
        let b = Params {
            r_max: 50,
            noise_std: vec![0.5],
            ..Params::arm()
        };
        let d = differences(&a, &b, false);
        assert_eq!(d.len(), 2, "{d:?}");
        assert!(
            d.iter().any(|s| s == "r-max: snapshot 200, config 50"),
            "{d:?}"
        );
        assert!(d.iter().any(|s| s.starts_with("noise-std: ")), "{d:?}");
        // Fitted keys are not compared for a fitted snapshot.
        assert_eq!(differences(&a, &b, true).len(), 1);
        assert!(differences(&a, &a, false).is_empty());
        let msg = ConfigMismatch { differences: d }.to_string();
        assert!(
            msg.contains("--config-wins") && msg.contains("r-max"),
            "{msg}"
        );
    }
}
