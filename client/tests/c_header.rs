//! `client/include/lsogp_protocol.h` against the Rust wire types: a C program (gcc, C11; and
//! the same source as C++11 with g++, which .ci/run installs) prints the size and alignment of every
//! struct and the offset of every field, and each must equal Rust's `size_of`, `align_of` and
//! `offset_of!`. The header's own static asserts check the documented numbers at compile time.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};
use std::path::Path;
use std::process::Command;

#[macro_use]
mod common;

use lsogp_client::wire::{BatchHeader, IngestHeader, Request, Response, Sample, WireStats};

/// `(struct, field)` pairs, expanded into both the C program and the Rust values.
macro_rules! layout {
    ($($s:ident { $($f:ident),* $(,)? })*) => {{
        let mut rust = BTreeMap::new();
        let mut c = String::new();
        $(
            rust.insert(format!("{}.size", stringify!($s)), size_of::<$s>());
            rust.insert(format!("{}.align", stringify!($s)), align_of::<$s>());
            c += &format!(
                "  printf(\"{s}.size %zu\\n\", sizeof(lsogp_{s}));\n  printf(\"{s}.align %zu\\n\", _Alignof(lsogp_{s}));\n",
                s = stringify!($s)
            );
            $(
                rust.insert(format!("{}.{}", stringify!($s), stringify!($f)), offset_of!($s, $f));
                c += &format!(
                    "  printf(\"{s}.{f} %zu\\n\", offsetof(lsogp_{s}, {f}));\n",
                    s = stringify!($s),
                    f = stringify!($f)
                );
            )*
        )*
        (rust, c)
    }};
}

fn program() -> (BTreeMap<String, usize>, String) {
    let (rust, body) = with_wire_structs!(layout);
    let src = format!(
        "#include <stdio.h>\n#include \"lsogp_protocol.h\"\n#ifdef __cplusplus\n#define _Alignof alignof\n#endif\nint main(void) {{\n  printf(\"version %u\\n\", LSOGP_PROTOCOL_VERSION);\n  printf(\"max_dx %d\\n\", LSOGP_MAX_DX);\n  printf(\"max_dy %d\\n\", LSOGP_MAX_DY);\n  printf(\"max_batch %d\\n\", LSOGP_MAX_BATCH);\n{body}  return 0;\n}}\n"
    );
    let mut rust = rust;
    rust.insert(
        "version".into(),
        lsogp_client::wire::PROTOCOL_VERSION as usize,
    );
    rust.insert("max_dx".into(), lsogp_client::wire::MAX_DX);
    rust.insert("max_dy".into(), lsogp_client::wire::MAX_DY);
    rust.insert("max_batch".into(), lsogp_client::wire::MAX_BATCH);
    // Constants: the C macro and the Rust value of each, printed by the program.
    use lsogp_client::wire::{settings::*, Kind, Status, EVENT_REQUEST, EVENT_SAMPLE};
    let consts: Vec<(&str, usize)> = vec![
        ("LSOGP_EVENT_SAMPLE", EVENT_SAMPLE),
        ("LSOGP_EVENT_REQUEST", EVENT_REQUEST),
        ("LSOGP_KIND_PREDICT", Kind::Predict as usize),
        ("LSOGP_KIND_JACOBIAN", Kind::Jacobian as usize),
        ("LSOGP_KIND_STATS", Kind::Stats as usize),
        ("LSOGP_KIND_SNAPSHOT", Kind::Snapshot as usize),
        ("LSOGP_KIND_RESET", Kind::Reset as usize),
        ("LSOGP_STATUS_OK", Status::Ok as usize),
        ("LSOGP_STATUS_BAD_VERSION", Status::BadVersion as usize),
        ("LSOGP_STATUS_UNKNOWN_KIND", Status::UnknownKind as usize),
        (
            "LSOGP_STATUS_DIMENSION_MISMATCH",
            Status::DimensionMismatch as usize,
        ),
        ("LSOGP_STATUS_BAD_INPUT", Status::BadInput as usize),
        ("LSOGP_STATUS_TIMEOUT", Status::Timeout as usize),
        ("LSOGP_STATUS_FAILED", Status::Failed as usize),
        ("LSOGP_DEFAULT_MAX_CLIENTS", DEFAULT_MAX_CLIENTS),
        ("LSOGP_CONTROL_CONNECTIONS", CONTROL_CONNECTIONS),
        ("LSOGP_SAMPLES_MAX_SUBSCRIBERS", SAMPLES_MAX_SUBSCRIBERS),
        ("LSOGP_SAMPLES_BUFFER", SAMPLES_BUFFER),
        ("LSOGP_QUERY_MAX_SERVERS", QUERY_MAX_SERVERS),
        ("LSOGP_QUERY_MAX_ACTIVE_REQUESTS", QUERY_MAX_ACTIVE_REQUESTS),
        ("LSOGP_QUERY_RESPONSE_BUFFER", QUERY_RESPONSE_BUFFER),
        ("LSOGP_WAKE_MAX_LISTENERS", WAKE_MAX_LISTENERS),
        (
            "LSOGP_BATCH_MAX_SLICE_LEN",
            lsogp_client::wire::MAX_BATCH * lsogp_client::wire::MAX_DX,
        ),
    ];
    let mut extra = String::new();
    for (name, v) in consts {
        rust.insert(name.to_string(), v);
        extra += &format!("  printf(\"{name} %lu\\n\", (unsigned long)({name}));\n");
    }
    let src = src.replace("  return 0;\n}", &format!("{extra}  return 0;\n}}"));
    (rust, src)
}

fn compile_and_run(compiler: &str, std: &str, ext: &str) -> BTreeMap<String, usize> {
    let include = Path::new(env!("CARGO_MANIFEST_DIR")).join("include");
    let dir =
        std::env::temp_dir().join(format!("lsogp-c-header-{}-{compiler}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (_, src) = program();
    let file = dir.join(format!("layout.{ext}"));
    std::fs::write(&file, src).unwrap();
    let exe = dir.join("layout");
    let out = Command::new(compiler)
        .args([std, "-Wall", "-Wextra", "-Werror", "-pedantic"])
        .arg("-I")
        .arg(&include)
        .arg(&file)
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {compiler}: {e}"));
    assert!(
        out.status.success(),
        "{compiler} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = Command::new(&exe).output().unwrap();
    assert!(run.status.success());
    let _ = std::fs::remove_dir_all(&dir);
    String::from_utf8(run.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let (k, v) = l.split_once(' ').unwrap();
            (k.to_string(), v.parse().unwrap())
        })
        .collect()
}

#[test]
fn c_layouts_equal_the_rust_layouts() {
    let (rust, _) = program();
    let c = compile_and_run("gcc", "-std=c11", "c");
    assert_eq!(c, rust);
    assert!(rust.len() > 60, "{} entries", rust.len());
}

#[test]
fn cpp_layouts_equal_the_rust_layouts() {
    // g++ is not part of the base machine; .ci/run installs it.
    let (rust, _) = program();
    assert_eq!(compile_and_run("g++", "-std=c++11", "cpp"), rust);
}
