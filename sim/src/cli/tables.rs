//! The tables `lsogp-sim stream --seeds` and `lsogp-sim demo` print (Markdown).

use std::fmt::Write as _;

use lsogp_sim::output::LatencyUs;
use lsogp_sim::stream::StreamSummary;

use super::demo::DemoRow;

/// One row per seed, then a summary line.
pub(crate) fn seeds(plant: &str, rate_hz: f64, rows: &[StreamSummary]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| seed | reached | iterations | p50 µs | p99 µs | max µs | deadline misses | model unavailable |");
    let _ = writeln!(
        out,
        "| ---: | :---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    );
    for s in rows {
        let l = &s.base.latency_us;
        let _ = writeln!(
            out,
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {} | {} |",
            s.base.seed,
            if s.base.reached { "yes" } else { "no" },
            s.base.iterations,
            l.p50,
            l.p99,
            l.max,
            s.deadline_misses,
            s.model_unavailable_iterations
        );
    }
    let ok: Vec<&StreamSummary> = rows.iter().filter(|s| s.base.reached).collect();
    let mut its: Vec<usize> = ok.iter().map(|s| s.base.iterations).collect();
    its.sort_unstable();
    let _ = writeln!(
        out,

        "\n{} over {} at {} Hz: {}/{} reached; iterations median {} max {}; deadline misses {}; model unavailable {}",
        plant,
        super::transport_label(rows.first().map(|s| s.transport).unwrap_or_default()),
        rate_hz,
        ok.len(),
        rows.len(),
        its.get(its.len() / 2).copied().unwrap_or(0),
        its.last().copied().unwrap_or(0),
        rows.iter().map(|s| s.deadline_misses).sum::<u64>(),
        rows.iter().map(|s| s.model_unavailable_iterations).sum::<u64>()
    );
    out
}

/// One row per run of the demo.
pub(crate) fn demo(rows: &[DemoRow]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| run | reached | iterations (paper: within) | p50 µs | p99 µs | max µs | 20 ms ÷ max | deadline misses | model unavailable |");
    let _ = writeln!(
        out,
        "| --- | :---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    );
    for r in rows {
        let s = &r.summary;
        let l: &LatencyUs = &s.base.latency_us;
        let ratio = 20_000.0 / l.max.max(1e-3);
        let ratio = if ratio < 10.0 {
            format!("{ratio:.2}×")
        } else {
            format!("{ratio:.0}×")
        };
        let _ = writeln!(
            out,
            "| {} at {} Hz | {} | {} ({}) | {:.1} | {:.1} | {:.1} | {ratio} | {} | {} |",
            s.base.task,
            s.rate_hz,
            if s.base.reached { "yes" } else { "no" },
            s.base.iterations,
            r.paper_iterations,
            l.p50,
            l.p99,
            l.max,
            s.deadline_misses,
            s.model_unavailable_iterations
        );
    }
    out
}
