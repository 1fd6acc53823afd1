//! The tables `lsogp-sim stream --seeds` and `lsogp-sim demo` print (Markdown).

use std::fmt::Write as _;

use lsogp_sim::output::LatencyUs;
use lsogp_sim::stream::StreamSummary;

use lsogp_sim::fleet::median;

use super::demo::DemoRow;
use super::fleet::{FleetRow, Models};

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

/// Per robot index: goals reached and median iterations in each mode, and their ratio.
pub(crate) fn fleet(title: &str, robots: usize, rows: &[FleetRow]) -> String {
    let mut t = String::new();
    let _ = writeln!(t, "{title}");
    let _ = writeln!(t);
    let _ = writeln!(
        t,
        "| robot | shared: reached | shared: median iterations | separate: reached | separate: median iterations | shared ÷ separate |"
    );
    let _ = writeln!(t, "| ---: | ---: | ---: | ---: | ---: | ---: |");
    let stats = |m: Models, k: usize| {
        let sel: Vec<&FleetRow> = rows
            .iter()
            .filter(|r| r.models == m && r.robot == k)
            .collect();
        let reached = sel.iter().filter(|r| r.reached).count();
        let mut its: Vec<f64> = sel.iter().map(|r| r.iterations as f64).collect();
        (reached, sel.len(), median(&mut its))
    };
    let cell = |(reached, n, med): (usize, usize, Option<f64>)| match med {
        Some(m) => (format!("{reached}/{n}"), format!("{m:.1}")),
        None => ("–".to_string(), "–".to_string()),
    };
    for k in 0..robots {
        let (s, p) = (stats(Models::Shared, k), stats(Models::Separate, k));
        let ratio = match (s.2, p.2) {
            (Some(x), Some(y)) if y > 0.0 => format!("{:.2}", x / y),
            _ => "–".to_string(),
        };
        let (s, p) = (cell(s), cell(p));
        let _ = writeln!(
            t,
            "| {k} | {} | {} | {} | {} | {ratio} |",
            s.0, s.1, p.0, p.1
        );
    }
    t
}
