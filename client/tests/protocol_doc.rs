//! `client/PROTOCOL.md` against the Rust wire types. A client written from the document alone
//! must get the layouts right, so every layout the document states is read from its text and
//! compared with the code:
//! - the struct tables (`| offset | type | field | meaning |` under a heading
//!   "`lsogp::Name` (N bytes)"): each row's offset, type and field name, in order, and together
//!   the whole struct;
//! - the inline layouts ("`lsogp::BatchHeader` (40 bytes): `version` u32 @0, …");
//! - `WireStats`' field list in order and its count of u64 and f64 fields;
//! - every "`X` (N bytes" size, and every `version` the document tells a client to send.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

#[macro_use]
mod common;

use std::mem::{offset_of, size_of};

use lsogp_client::wire::{
    BatchHeader, IngestHeader, Request, Response, Sample, WireStats, PROTOCOL_VERSION,
};

/// One field of a Rust wire struct: name, offset, type name (`u32`, `[f64; 32]`, …).
#[derive(Debug, Clone, PartialEq, Eq)]
struct Field {
    name: String,
    offset: usize,
    ty: String,
}

/// The type name of the field a closure projects, shortened to the last path segment.
fn type_of<S, T: 'static, G: Fn(&S) -> &T>(_: G) -> String {
    let full = std::any::type_name::<T>();
    full.rsplit("::").next().unwrap_or(full).to_string()
}

/// `(name, size, fields)` of each wire struct; the compiler checks that every field named
/// exists, and [`fields_cover_the_structs`] that none is left out (the list:
/// `with_wire_structs!` in tests/common).
macro_rules! layouts {
    ($($s:ident { $($f:ident),* $(,)? })*) => {
        vec![$(
            (
                stringify!($s),
                size_of::<$s>(),
                vec![$(Field {
                    name: stringify!($f).to_string(),
                    offset: offset_of!($s, $f),
                    ty: type_of(|s: &$s| &s.$f),
                }),*],
            )
        ),*]
    };
}

fn rust_layouts() -> Vec<(&'static str, usize, Vec<Field>)> {
    with_wire_structs!(layouts)
}

fn layout(name: &str) -> (usize, Vec<Field>) {
    rust_layouts()
        .into_iter()
        .find(|(n, _, _)| *n == name)
        .map(|(_, size, fields)| (size, fields))
        .unwrap_or_else(|| panic!("PROTOCOL.md names a struct the code has not: {name}"))
}

fn doc() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/PROTOCOL.md");
    std::fs::read_to_string(path).expect("client/PROTOCOL.md")
}

/// The size in bytes of a type as the document writes it: `u32`, `f64[32]`, `` `WireStats` ``.
fn doc_type_size(ty: &str) -> usize {
    match ty.trim_matches('`') {
        "u32" => 4,
        "u64" | "f64" => 8,
        "WireStats" => size_of::<WireStats>(),
        t => {
            let (elem, n) = t
                .strip_suffix(']')
                .and_then(|t| t.split_once('['))
                .unwrap_or_else(|| panic!("PROTOCOL.md: unknown type {t}"));
            doc_type_size(elem) * n.parse::<usize>().expect("array length")
        }
    }
}

/// A document type in the Rust spelling `type_of` gives (`f64[32]` → `[f64; 32]`).
fn rust_spelling(ty: &str) -> String {
    let t = ty.trim_matches('`');
    match t.strip_suffix(']').and_then(|t| t.split_once('[')) {
        Some((elem, n)) => format!("[{elem}; {n}]"),
        None => t.to_string(),
    }
}

/// The size in bytes of a type in the Rust spelling `type_of` gives (`[f64; 32]`).
fn rust_type_size(ty: &str) -> usize {
    match ty.strip_prefix('[').and_then(|t| t.strip_suffix(']')) {
        Some(t) => {
            let (elem, n) = t.split_once("; ").expect("an array type");
            doc_type_size(elem) * n.parse::<usize>().expect("array length")
        }
        None => doc_type_size(ty),
    }
}

/// The `(name, size)` of a heading or sentence that starts with "`lsogp::Name` (N bytes".
fn struct_intro(line: &str) -> Option<(String, usize)> {
    let at = line.find("`lsogp::")?;
    let rest = &line[at + "`lsogp::".len()..];
    let (name, rest) = rest.split_once('`')?;
    // "`lsogp::Name` (N bytes" or "`lsogp::Name`, its N bytes".
    let rest = rest
        .strip_prefix(" (")
        .or_else(|| rest.strip_prefix(", its "))?;
    let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
    let after = &rest[digits.len()..];
    after
        .starts_with(" bytes")
        .then(|| (name.to_string(), digits.parse().ok()))
        .and_then(|(n, s)| s.map(|s| (n, s)))
}

/// The struct tables: for each heading "`lsogp::Name` (N bytes)", its name, size and rows.
fn doc_tables(doc: &str) -> Vec<(String, usize, Vec<Field>)> {
    let mut out: Vec<(String, usize, Vec<Field>)> = Vec::new();
    let mut current: Option<usize> = None;
    for line in doc.lines() {
        if line.starts_with("## ") {
            current = struct_intro(line).map(|(name, size)| {
                out.push((name, size, Vec::new()));
                out.len() - 1
            });
            continue;
        }
        let (Some(i), Some(row)) = (current, line.strip_prefix('|')) else {
            continue;
        };
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        let Ok(offset) = cells[0].parse::<usize>() else {
            continue; // the header and the separator row
        };
        out[i].2.push(Field {
            name: cells[2].trim_matches('`').to_string(),
            offset,
            ty: cells[1].to_string(),
        });
    }
    out
}

/// The inline layouts: "`lsogp::Name` (N bytes): `f` u32 @0, `g` u64 @8, …." up to the
/// paragraph's end.
fn doc_inline(doc: &str) -> Vec<(String, usize, Vec<Field>)> {
    let mut out = Vec::new();
    for para in doc.split("\n\n") {
        let text = para.replace('\n', " ");
        let Some((name, size)) = struct_intro(&text) else {
            continue;
        };
        let Some((_, list)) = text.split_once(" bytes): ") else {
            continue;
        };
        let fields = list
            .split(", ")
            .map(|item| {
                let item = item.trim_end_matches('.');
                let mut words = item.split_whitespace();
                let (f, ty, off) = (words.next(), words.next(), words.next());
                let off = off.and_then(|o| o.strip_prefix('@'));
                match (f, ty, off) {
                    (Some(f), Some(ty), Some(off)) => Field {
                        name: f.trim_matches('`').to_string(),
                        offset: off.parse().expect("offset"),
                        ty: ty.to_string(),
                    },
                    _ => panic!("PROTOCOL.md {name}: cannot read `{item}`"),
                }
            })
            .collect();
        out.push((name, size, fields));
    }
    out
}

/// Compare one documented struct with the code: size, and every field's name, offset and
/// type in order, the fields following one another with no gap to the struct's end.
fn check_struct(name: &str, size: usize, fields: &[Field]) {
    let (rust_size, rust) = layout(name);
    assert_eq!(size, rust_size, "{name}: documented size");
    let names: Vec<&str> = fields.iter().map(|f| f.name.as_str()).collect();
    let rust_names: Vec<&str> = rust.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, rust_names, "{name}: documented fields");
    for (d, r) in fields.iter().zip(&rust) {
        assert_eq!(d.offset, r.offset, "{name}.{}: documented offset", d.name);
        assert_eq!(
            rust_spelling(&d.ty),
            r.ty,
            "{name}.{}: documented type",
            d.name
        );
    }
    for (d, next) in fields.iter().zip(fields.iter().skip(1)) {
        let end = d.offset + doc_type_size(&d.ty);
        assert_eq!(
            end, next.offset,
            "{name}.{}: a gap or overlap after it",
            d.name
        );
    }
    let last = fields.last().expect("fields");
    assert_eq!(
        last.offset + doc_type_size(&last.ty),
        size,
        "{name}: the last field does not end the struct"
    );
}

#[test]
fn fields_cover_the_structs() {
    // The field lists above must name every field: with no padding in these repr(C) structs,
    // the fields' sizes add up to the struct's only if none is missing.
    for (name, size, fields) in rust_layouts() {
        let mut sorted = fields.clone();
        sorted.sort_by_key(|f| f.offset);
        assert_eq!(sorted, fields, "{name}: fields listed out of order");
        let sum: usize = fields.iter().map(|f| rust_type_size(&f.ty)).sum();
        assert_eq!(sum, size, "{name}: a field is missing from the list");
    }
}

#[test]
fn struct_tables_match_the_code() {
    let doc = doc();
    let tables = doc_tables(&doc);
    let names: Vec<&str> = tables.iter().map(|t| t.0.as_str()).collect();
    assert_eq!(names, ["Sample", "Request", "Response"], "tables found");
    for (name, size, fields) in &tables {
        check_struct(name, *size, fields);
    }
}

#[test]
fn inline_layouts_match_the_code() {
    let doc = doc();
    let inline = doc_inline(&doc);
    let names: Vec<&str> = inline.iter().map(|t| t.0.as_str()).collect();
    assert_eq!(
        names,
        ["BatchHeader", "IngestHeader"],
        "inline layouts found"
    );
    for (name, size, fields) in &inline {
        check_struct(name, *size, fields);
    }
}

#[test]
fn wire_stats_fields_are_listed_in_order() {
    let doc = doc();
    let start = doc.find("`WireStats` (").expect("the WireStats paragraph");
    let end = start + doc[start..].find("Only a stats response").expect("its end");
    let text = &doc[start..end];
    let (_, rust) = layout("WireStats");
    // The counts "eighteen u64, four f64, fifteen u64" against the field types in order.
    let words = [
        "one",
        "two",
        "three",
        "four",
        "five",
        "six",
        "seven",
        "eight",
        "nine",
        "ten",
        "eleven",
        "twelve",
        "thirteen",
        "fourteen",
        "fifteen",
        "sixteen",
        "seventeen",
        "eighteen",
        "nineteen",
        "twenty",
    ];
    let counts = text
        .split_once("bytes: ")
        .and_then(|(_, r)| r.split_once(", in this order"))
        .expect("the counts")
        .0;
    let mut runs = Vec::new();
    for run in counts.split(", ") {
        let (n, ty) = run.split_once(' ').expect("a count and a type");
        let n = words
            .iter()
            .position(|w| *w == n)
            .expect("a count in words")
            + 1;
        runs.push((ty.to_string(), n));
    }
    let mut rust_runs: Vec<(String, usize)> = Vec::new();
    for f in &rust {
        match rust_runs.last_mut() {
            Some((ty, n)) if *ty == f.ty => *n += 1,
            _ => rust_runs.push((f.ty.clone(), 1)),
        }
    }
    assert_eq!(
        runs, rust_runs,
        "WireStats: the documented runs of u64 and f64"
    );
    let size: usize = text["`WireStats` (".len()..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect::<String>()
        .parse()
        .expect("size");
    assert_eq!(size, size_of::<WireStats>(), "WireStats: documented size");
    // The field names in the order the text gives them (other code spans in between, such as
    // flags and formulas, are not field names and are skipped).
    let field_names: Vec<&str> = rust.iter().map(|f| f.name.as_str()).collect();
    let spans: Vec<&str> = text
        .split('`')
        .skip(1)
        .step_by(2)
        .filter(|s| field_names.contains(s))
        .collect();
    let mut seen = Vec::new();
    for s in spans {
        if !seen.contains(&s) {
            seen.push(s);
        }
    }
    assert_eq!(seen, field_names, "WireStats: the fields named, in order");
}

#[test]
fn every_size_and_version_stated_matches_the_code() {
    let doc = doc();
    let first = doc.lines().next().expect("a title");
    assert_eq!(
        first,
        format!("# lsogp wire protocol, version {PROTOCOL_VERSION}"),
        "the title's version"
    );
    let mut sizes = 0;
    for para in doc.split("\n\n") {
        let text = para.replace('\n', " ");
        for (at, _) in text.match_indices("`lsogp::") {
            if let Some((name, size)) = struct_intro(&text[at..]) {
                assert_eq!(size, layout(&name).0, "\"`lsogp::{name}` ({size} bytes\"");
                sizes += 1;
            }
        }
    }
    assert!(sizes >= 8, "only {sizes} sizes found in PROTOCOL.md");
    // `version` as a field a client fills in: the tables' rows and "with `version` N".
    let mut versions = 0;
    for line in doc.lines() {
        if let Some(v) = line.strip_prefix("| 0 | u32 | `version` | ") {
            let v = v.trim_end_matches(" |");
            assert_eq!(v, PROTOCOL_VERSION.to_string(), "a table's version: {line}");
            versions += 1;
        }
    }
    let text = doc.replace('\n', " ");
    for (at, _) in text.match_indices("with `version` ") {
        let v: String = text[at + "with `version` ".len()..]
            .chars()
            .take_while(char::is_ascii_digit)
            .collect();
        assert_eq!(
            v,
            PROTOCOL_VERSION.to_string(),
            "near: {}",
            &text[at..at + 40]
        );
        versions += 1;
    }
    assert!(
        versions >= 5,
        "only {versions} versions found in PROTOCOL.md"
    );
}
