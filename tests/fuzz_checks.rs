// The properties the fuzz targets check, one function per target, shared by
// the libFuzzer binaries (`fuzz/fuzz_targets/*.rs` include this file) and by
// the integration test that replays the seed corpora and every input a
// fuzzer once crashed on (`tests/integration/fuzz_corpus.rs`). A property
// that fails panics: libFuzzer records the input; the test names it.

use toolcal::pointset::{parse_points, read_points, to_csv, Format, ReadOptions};
use toolcal::rapid::literal::parse_value;
use toolcal::rapid::module::{check_tools, parse_module, replace_tooldata};
use toolcal::rapid::{Record as _, ToolData};
use toolcal::rws::digest::parse_challenge;
use toolcal::rws::wire::{parse_json, parse_xhtml};
use toolcal::virtual_controller::controller::{Method, Request};
use toolcal::virtual_controller::{Controller, DEFAULT_MODULES};

/// The point-file readers, every format, on any bytes (not only UTF-8):
/// points or a clear error; what is read is finite, has one line number
/// (and, where present, one positive σ and one name) per point, and
/// round-trips through `to_csv`.
pub(crate) fn points(data: &[u8]) {
    let check = |set: &toolcal::pointset::PointSet| {
        let n = set.points.len();
        assert!(n > 0 && set.lines.len() == n);
        assert!(set.points.iter().all(|p| p.coords.iter().all(|c| c.is_finite())));
        if let Some(s) = &set.sigma_mm {
            assert!(s.len() == n && s.iter().all(|x| x.is_finite() && *x > 0.0), "σ: {s:?}");
        }
        if let Some(names) = &set.names {
            assert_eq!(names.len(), n);
        }
        let again = parse_points(&to_csv(&set.points)).expect("to_csv output parses");
        assert_eq!(again.points.len(), n);
    };
    for format in Format::ALL {
        let opts = ReadOptions { format: Some(format), ..ReadOptions::default() };
        if let Ok(set) = read_points("fuzz", data, &opts) {
            check(&set);
        }
    }
    if let Ok(set) = read_points("fuzz.csv", data, &ReadOptions::default()) {
        check(&set);
    }
}

/// RAPID literals: the value grammar and the tooldata record; a tooldata
/// that parses prints to a literal that parses and prints the same.
pub(crate) fn rapid_literal(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let _ = parse_value(text);
    if let Ok(t) = ToolData::parse(text) {
        let printed = t.to_string();
        let back = ToolData::parse(&printed).expect("a printed tooldata parses");
        assert_eq!(back.to_string(), printed, "printing is stable");
    }
}

/// RAPID modules: parse, check the tools, replace a tooldata in place; a
/// module with a replaced tooldata parses again.
pub(crate) fn rapid_module(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(m) = parse_module(text) else { return };
    let _ = check_tools(&m);
    let new = ToolData::parse("[TRUE,[[1,2,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").expect("literal");
    for d in m.declarations.iter().filter(|d| d.type_name.eq_ignore_ascii_case("tooldata")).take(2) {
        if let Ok(out) = replace_tooldata(text, &d.name, &new) {
            parse_module(&out).expect("a module with a replaced tooldata parses");
        }
    }
}

/// What a controller sends: RWS 1.0 XHTML, RWS 2.0 JSON, a Digest
/// challenge, on any bytes (a body that is not UTF-8 is read as the client
/// reads it, lossily). Then the round trip through the virtual controller:
/// a RAPID string made of the input, written and read back over XHTML and
/// JSON, reads back exactly as written — or, refused, changes nothing.
pub(crate) fn rws_wire(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let _ = parse_xhtml(&text);
    let _ = parse_json(&text);
    let _ = parse_challenge(&text);
    let Ok(mut c) = Controller::new("IRB4400-fuzz", &DEFAULT_MODULES) else { return };
    let req = |method, path: &str, query: &[(&str, &str)], form: &[(&str, &str)], rws2| Request {
        method,
        path: path.into(),
        query: query.iter().map(|(k, v)| ((*k).into(), (*v).into())).collect(),
        form: form.iter().map(|(k, v)| ((*k).into(), (*v).into())).collect(),
        body: Vec::new(),
        now: "2026-12-16 T 12:00:00".into(),
        session: 1,
        rws2,
    };
    let path = "/rw/rapid/symbol/data/RAPID/T_ROB1/TcExchange/tcMessage";
    // XHTML, RWS 1.0's JSON (`?json=1`) and RWS 2.0's HAL JSON.
    let read = |c: &mut Controller, how: u8| {
        let query: &[(&str, &str)] = if how > 0 { &[("json", "1")] } else { &[] };
        let r = c.handle(&req(Method::Get, path, query, &[], how == 2));
        assert_eq!(r.status, 200, "{}", r.body);
        let body = if how == 0 { parse_xhtml(&r.body) } else { parse_json(&r.body) };
        match body.expect("the controller's own answer parses") {
            toolcal::rws::wire::Body::State(items) => {
                items.iter().find_map(|i| i.field("value").map(str::to_string)).expect("a value")
            }
            other => panic!("{other:?}"),
        }
    };
    let before = read(&mut c, 0);
    // A RAPID string literal of the input (quotes and backslashes doubled).
    let inner: String = text.chars().filter(|ch| !ch.is_control()).take(90).collect();
    let literal = format!("\"{}\"", inner.replace('\\', "\\\\").replace('"', "\"\""));
    let m = c.handle(&req(Method::Post, "/rw/mastership/rapid", &[("action", "request")], &[], false));
    assert!(m.status < 300, "mastership: {} {}", m.status, m.body);
    let w = c.handle(&req(Method::Post, path, &[("action", "set")], &[("value", &literal)], false));
    let expected = if w.status < 300 { literal.clone() } else { before };
    for how in 0..3 {
        assert_eq!(read(&mut c, how), expected, "format {how}, after {} for {literal:?}", w.status);
    }
}

fn pairs(s: &str) -> Vec<(String, String)> {
    s.split('&')
        .filter(|p| !p.is_empty())
        .map(|p| match p.split_once('=') {
            Some((k, v)) => (k.to_string(), v.to_string()),
            None => (p.to_string(), String::new()),
        })
        .collect()
}

/// The virtual controller's request handling, statefully: each line is one
/// request `METHOD path?query#form|body` (`G`, `P`, `U`, else DELETE; a
/// backslash-n in the body is a newline) against one controller, so
/// sequences (load a module, write a symbol, take mastership, …) are
/// explored. Every request gets an answer with a real HTTP status.
pub(crate) fn vc_request(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let Ok(mut c) = Controller::new("IRB4400-fuzz", &DEFAULT_MODULES) else { return };
    for (i, line) in text.lines().take(32).enumerate() {
        let split = line.char_indices().nth(1).map_or(line.len(), |(k, _)| k);
        let (m, rest) = line.split_at(split);
        let method = match m {
            "G" => Method::Get,
            "P" => Method::Post,
            "U" => Method::Put,
            _ => Method::Delete,
        };
        let (rest, body) = rest.split_once('|').unwrap_or((rest, ""));
        let (rest, form) = rest.split_once('#').unwrap_or((rest, ""));
        let (path, query) = rest.split_once('?').unwrap_or((rest, ""));
        let req = Request {
            method,
            path: path.to_string(),
            query: pairs(query),
            form: pairs(form),
            body: body.replace("\\n", "\n").into_bytes(),
            now: "2026-12-16 T 12:00:00".into(),
            session: 1 + (i as u64 % 2),
            rws2: i % 5 == 4,
        };
        let r = c.handle(&req);
        assert!((100..600).contains(&r.status), "status {} for {line:?}", r.status);
    }
}
