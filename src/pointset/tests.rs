use super::*;
use proptest::prelude::*;

fn read(name: &str, text: &str) -> Result<PointSet, PointSetError> {
    read_points(name, text.as_bytes(), &ReadOptions::default())
}

#[test]
fn csv_with_header_and_extra_columns() {
    let s = "id,X [mm],y_mm,z,quality\n1,1.5,2,3,9\n2,4,5,6e1,9\n";
    let p = parse_points(s).unwrap();
    assert_eq!(p.points, vec![Point3::new(1.5, 2.0, 3.0), Point3::new(4.0, 5.0, 60.0)]);
    assert_eq!(p.lines, vec![2, 3]);
    assert_eq!(p.warnings.len(), 1, "{:?}", p.warnings);
    assert!(p.units_stated && p.units == Units::Mm);
    assert_eq!(p.names.as_deref(), Some(&["1".to_string(), "2".to_string()][..]));
}

#[test]
fn plain_with_comments_crlf_bom() {
    let s = "\u{feff}# FP7000 export\r\n1 2 3 # first\r\n\r\n  -4.5\t5 6\r\n";
    let p = read("scan.txt", s).unwrap();
    assert_eq!(p.points.len(), 2);
    assert_eq!(p.lines, vec![2, 4]);
}

#[test]
fn errors_name_the_line() {
    assert_eq!(
        parse_points("1 2 3\n1 two 3\n"),
        Err(PointSetError::NotANumber { line: 2, column: 2, value: "two".into() })
    );
    assert!(matches!(parse_points("1 2 3\n1 NaN 3\n"), Err(PointSetError::NonFinite { line: 2, .. })));
    assert!(matches!(parse_points("1 2 3\n1 inf 3\n"), Err(PointSetError::NonFinite { line: 2, .. })));
    assert_eq!(parse_points("1 2\n"), Err(PointSetError::TooFewColumns { line: 1, found: 2, need: 3 }));
    assert_eq!(parse_points("# nothing\n\n"), Err(PointSetError::Empty));
    assert!(matches!(parse_points("a,b,c\n1,2,3\n"), Err(PointSetError::MissingColumn { missing: "x", .. })));
    // A header in the middle of the data is just a bad line.
    assert!(matches!(parse_points("1 2 3\nx y z\n"), Err(PointSetError::NotANumber { line: 2, .. })));
}

#[test]
fn round_trip() {
    let pts = vec![Point3::new(1.25, -2.5, 1800.123456), Point3::new(0.0, 0.0, 0.0)];
    assert_eq!(parse_points(&to_csv(&pts)).unwrap().points, pts);
}

#[test]
fn decimal_commas_are_read_where_unambiguous_and_refused_where_not() {
    let want = vec![Point3::new(106.366161, 20.631748, 1500.5), Point3::new(-1.25, 2.0, 3.0)];
    for text in [
        "106,366161;20,631748;1500,5\n-1,25;2;3\n",
        "x;y;z\n106,366161;20,631748;1500,5\n-1,25;2;3\n",
        "106,366161\t20,631748\t1500,5\n-1,25\t2\t3\n",
        "106,366161 20,631748 1500,5\n-1,25 2 3\n",
    ] {
        let p = read("pts.csv", text).unwrap_or_else(|e| panic!("{text:?}: {e}"));
        assert_eq!(p.points, want, "{text:?}");
        assert!(p.warnings.is_empty(), "{text:?}: {:?}", p.warnings);
    }
    // Commas between values and inside them: never read as six columns.
    let e = read("pts.csv", "106,366161,20,631748,1500,5\n").unwrap_err();
    assert!(matches!(e, PointSetError::AmbiguousDecimalComma { line: 1, fields: 6, expected: 3, .. }), "{e}");
    let e = read("pts.csv", "x,y,z\n106,366161,20,631748,1500,5\n").unwrap_err();
    assert!(matches!(e, PointSetError::AmbiguousDecimalComma { line: 2, fields: 6, .. }), "{e}");
    assert!(e.to_string().contains("';'"), "the refusal says how to export: {e}");
    // With decimal points, extra comma-separated columns are extra columns.
    let p = read("pts.csv", "1.5,2.5,3.5,0.7\n").unwrap();
    assert_eq!(p.points, vec![Point3::new(1.5, 2.5, 3.5)]);
    assert_eq!(p.warnings.len(), 1);
}

#[test]
fn named_points_with_sigma_and_components() {
    let text = "// Spatial Analyzer export\n// Units: Millimeters\n\
                A::rim::P1, 10.0, 20.0, 30.0, 0.05\n\
                A::rim::P2 11.0 21.0 31.0 0.10\n";
    let p = read("export.txt", text).unwrap();
    assert_eq!(p.format, Format::Named);
    assert_eq!(p.names.as_deref().unwrap(), ["A::rim::P1", "A::rim::P2"]);
    assert_eq!(p.sigma_mm.as_deref(), Some(&[0.05, 0.10][..]));
    assert!(p.units_stated);
    let c = read("x.txt", "tip1 1 2 3 0.03 0.04 0.12\n").unwrap();
    let rms = ((0.03f64.powi(2) + 0.04f64.powi(2) + 0.12f64.powi(2)) / 3.0).sqrt();
    assert!((c.sigma_mm.unwrap()[0] - rms).abs() < 1e-12);
    // Select by glob; a glob that matches nothing is refused by name.
    let opts = ReadOptions { select: Some("*P2".into()), ..Default::default() };
    let s = read_points("export.txt", text.as_bytes(), &opts).unwrap();
    assert_eq!((s.points.len(), s.lines.as_slice()), (1, &[4][..]));
    let none = ReadOptions { select: Some("TIP*".into()), ..Default::default() };
    let e = read_points("export.txt", text.as_bytes(), &none).unwrap_err();
    assert!(matches!(e, PointSetError::SelectMatchedNothing { count: 2, .. }), "{e}");
    let e = read_points("p.csv", b"1,2,3\n", &none).unwrap_err();
    assert!(matches!(e, PointSetError::NoNames { .. }), "{e}");
    // σ ≤ 0 is refused, naming the line.
    assert_eq!(
        read("x.txt", "p 1 2 3 0.1\nq 1 2 3 0\n"),
        Err(PointSetError::BadSigma { line: 2, value: 0.0 })
    );
    assert!(matches!(read("x.txt", "p 1 2 3 -0.1\n"), Err(PointSetError::BadSigma { line: 1, .. })));
}

#[test]
fn units_are_stated_asked_for_or_millimetres_and_never_contradicted() {
    let p = read("s.csv", "x [m],y [m],z [m]\n0.1,0.2,0.3\n").unwrap();
    assert!((p.points[0] - Point3::new(100.0, 200.0, 300.0)).norm() < 1e-9);
    assert_eq!(p.units, Units::M);
    let inch = ReadOptions { units: Some(Units::In), ..Default::default() };
    let q = read_points("s.txt", b"1 2 3\n", &inch).unwrap();
    assert!((q.points[0] - Point3::new(25.4, 50.8, 76.2)).norm() < 1e-9);
    let mm = ReadOptions { units: Some(Units::Mm), ..Default::default() };
    let e = read_points("s.csv", b"# units: m\n1,2,3\n", &mm).unwrap_err();
    assert!(matches!(e, PointSetError::UnitsContradict { stated: Units::M, given: Units::Mm, .. }), "{e}");
    assert!(e.to_string().contains("line 1"), "{e}");
    // σ scales with the coordinates.
    let s = read("s.csv", "x_m,y_m,z_m,sigma\n1,2,3,0.0001\n").unwrap();
    assert!((s.sigma_mm.unwrap()[0] - 0.1).abs() < 1e-12);
}

#[test]
fn a_column_map_reads_headerless_text_and_a_wrong_one_is_refused() {
    let cols = ColumnMap { x: 2, y: 3, z: 4, sigma: Some(5), name: Some(1) };
    let opts = ReadOptions { columns: Some(cols), ..Default::default() };
    let p = read_points("a.txt", b"p1 1 2 3 0.2\np2 4 5 6 0.3\n", &opts).unwrap();
    assert_eq!(p.points[1], Point3::new(4.0, 5.0, 6.0));
    assert_eq!(p.sigma_mm.as_deref(), Some(&[0.2, 0.3][..]));
    let wide = ReadOptions {
        columns: Some(ColumnMap { x: 1, y: 2, z: 7, sigma: None, name: None }),
        ..Default::default()
    };
    let e = read_points("a.txt", b"1 2 3 4\n", &wide).unwrap_err();
    assert_eq!(e, PointSetError::TooFewColumns { line: 1, found: 4, need: 7 });
    let zero = ReadOptions {
        columns: Some(ColumnMap { x: 0, y: 1, z: 2, sigma: None, name: None }),
        ..Default::default()
    };
    assert!(matches!(read_points("a.txt", b"1 2 3\n", &zero), Err(PointSetError::Usage(_))));
}

#[test]
fn pts_blocks_and_a_truncated_count() {
    let p = read("scan.pts", "3\n1 2 3 -120 10 20 30\n4 5 6 -100 1 2 3\n7 8 9 0 0 0 0\n1\n0 0 1\n").unwrap();
    assert_eq!(p.format, Format::Pts);
    assert_eq!(p.points.len(), 4);
    assert_eq!(detect("scan.dat", b"2\n1 2 3\n4 5 6\n"), Format::Pts);
    let e = read("scan.pts", "3\n1 2 3\n4 5 6\n").unwrap_err();
    assert!(e.to_string().contains("says 3 points") && e.to_string().contains("after 2"), "{e}");
}

fn ply_binary(points: &[[f32; 3]], sigma: Option<&[f32]>) -> Vec<u8> {
    let mut h = format!(
        "ply\nformat binary_little_endian 1.0\ncomment units mm\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        points.len()
    );
    if sigma.is_some() {
        h.push_str("property float sigma\n");
    }
    h.push_str("end_header\n");
    let mut b = h.into_bytes();
    for (i, p) in points.iter().enumerate() {
        for c in p {
            b.extend_from_slice(&c.to_le_bytes());
        }
        if let Some(s) = sigma {
            b.extend_from_slice(&s[i].to_le_bytes());
        }
    }
    b
}

#[test]
fn ply_ascii_and_binary_and_their_damage() {
    let ascii =
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\n\
                 element face 0\nproperty list uchar int vertex_indices\nend_header\n1.5 2 3\n4 5 6.25\n";
    let p = read("a.ply", ascii).unwrap();
    assert_eq!(p.format, Format::Ply);
    assert_eq!(p.points, vec![Point3::new(1.5, 2.0, 3.0), Point3::new(4.0, 5.0, 6.25)]);
    let bin = ply_binary(&[[1.0, 2.0, 3.0], [4.0, 5.5, 6.0]], Some(&[0.1, 0.2]));
    let q = read_points("scan.bin", &bin, &ReadOptions::default()).unwrap();
    assert_eq!(q.format, Format::Ply, "detected from the content");
    assert_eq!(q.points[1], Point3::new(4.0, 5.5, 6.0));
    assert!((q.sigma_mm.as_ref().unwrap()[1] - 0.2).abs() < 1e-7);
    assert!(q.units_stated);
    let cut = &bin[..bin.len() - 5];
    let e = read_points("scan.ply", cut, &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, PointSetError::Malformed { format: Format::Ply, .. }), "{e}");
    assert!(e.to_string().contains("vertex"), "{e}");
    let bad = ply_binary(&[[1.0, 2.0, 3.0]], Some(&[-1.0]));
    assert!(matches!(
        read_points("s.ply", &bad, &ReadOptions::default()),
        Err(PointSetError::BadSigma { line: 1, .. })
    ));
    let noz =
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
    assert!(read("n.ply", noz).unwrap_err().to_string().contains("no property z"));
}

fn e57_bytes(scans: &[(&[[f64; 3]], Option<e57::Transform>)]) -> Vec<u8> {
    use e57::{E57Writer, Record, RecordValue};
    let mut cur = std::io::Cursor::new(Vec::new());
    {
        let mut w = E57Writer::new(&mut cur, "guid-file").unwrap();
        for (k, (pts, pose)) in scans.iter().enumerate() {
            let proto = vec![Record::CARTESIAN_X_F64, Record::CARTESIAN_Y_F64, Record::CARTESIAN_Z_F64];
            let mut pc = w.add_pointcloud(&format!("guid-scan-{k}"), proto).unwrap();
            pc.set_transform(pose.clone());
            for p in *pts {
                pc.add_point(p.iter().map(|c| RecordValue::Double(*c)).collect()).unwrap();
            }
            pc.finalize().unwrap();
        }
        w.finalize().unwrap();
    }
    cur.into_inner()
}

#[test]
fn e57_every_scan_with_its_pose_in_metres_and_a_damaged_page() {
    let pose = e57::Transform {
        rotation: e57::Quaternion { w: 0.0, x: 0.0, y: 0.0, z: 1.0 }, // 180° about z
        translation: e57::Translation { x: 1.0, y: 0.0, z: 0.0 },
    };
    let bytes = e57_bytes(&[(&[[0.1, 0.2, 0.3]], None), (&[[0.1, 0.2, 0.3]], Some(pose))]);
    let p = read_points("scan.e57", &bytes, &ReadOptions::default()).unwrap();
    assert_eq!(p.format, Format::E57);
    assert_eq!(p.units, Units::M);
    assert!((p.points[0] - Point3::new(100.0, 200.0, 300.0)).norm() < 1e-9);
    assert!((p.points[1] - Point3::new(900.0, -200.0, 300.0)).norm() < 1e-9, "{:?}", p.points[1]);
    let mm = ReadOptions { units: Some(Units::Mm), ..Default::default() };
    assert!(matches!(read_points("scan.e57", &bytes, &mm), Err(PointSetError::UnitsContradict { .. })));
    // One flipped byte in the second page: the page's CRC refuses it.
    let mut damaged = bytes.clone();
    let at = 1024 + 100;
    damaged[at] ^= 0x5a;
    let e = read_points("scan.e57", &damaged, &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, PointSetError::Malformed { format: Format::E57, .. }), "{e}");
    let e = read_points("scan.e57", &bytes[..bytes.len() / 2], &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, PointSetError::Malformed { format: Format::E57, .. }), "{e}");
}

#[test]
fn globs() {
    assert!(glob_match("A::*::P?", "A::rim::P1"));
    assert!(!glob_match("A::*::P?", "A::rim::P10"));
    assert!(glob_match("*", ""));
    assert!(glob_match("*TIP*", "tool_TIP_3"));
    assert!(!glob_match("TIP", "TIP1"));
    assert!(glob_match("a*b*c", "aXXbYYc"));
}

#[test]
fn detection_by_signature_extension_and_shape() {
    assert_eq!(detect("f.csv", b"1;2;3\n"), Format::Csv);
    assert_eq!(detect("f.txt", b"1 2 3\n"), Format::Text);
    assert_eq!(detect("f.txt", b"P1 1 2 3\n"), Format::Named);
    assert_eq!(detect("f.xyz", b"x y z\n1 2 3\n"), Format::Text);
    assert_eq!(detect("f.csv", b"name,x,y,z\nP1,1,2,3\n"), Format::Named);
    assert_eq!(detect("f", b"ASTM-E57 rest"), Format::E57);
    assert_eq!(Format::parse("PLY").unwrap(), Format::Ply);
    assert!(Format::parse("las").is_err());
}

proptest! {
    /// Hostile input never panics.
    #[test]
    fn never_panics(s in "\\PC{0,400}") {
        let _ = parse_points(&s);
        let _ = read("x.txt", &s);
        let _ = read("x.pts", &s);
    }

    #[test]
    fn never_panics_numeric_like(s in "[0-9eE+\\-., \t\n#xyzXYZ;/]{0,300}") {
        let _ = parse_points(&s);
        let _ = read_points("x.txt", s.as_bytes(), &ReadOptions { format: Some(Format::Named), ..Default::default() });
    }

    #[test]
    fn binary_readers_never_panic(b in proptest::collection::vec(any::<u8>(), 0..600)) {
        let mut ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        ply.extend_from_slice(&b);
        let _ = read_points("x.ply", &ply, &ReadOptions::default());
        let _ = read_points("x.ply", &b, &ReadOptions::default());
        let mut e = b"ASTM-E57".to_vec();
        e.extend_from_slice(&b);
        let _ = read_points("x.e57", &e, &ReadOptions::default());
    }
}

#[test]
fn a_big_table_read_on_every_core_is_the_same_as_one_pass() {
    // ~7 MB: past the size where the rows are parsed in parallel chunks.
    let n = 200_000;
    let mut text = String::from("# units: mm\nx;y;z;sigma\n");
    for i in 0..n {
        text.push_str(&format!("{},5;{};-{},25;0,1\n", i, i % 977, i % 13));
        if i % 50_000 == 7 {
            text.push_str("# a comment in the middle\n\n");
        }
    }
    let p = read("big.csv", &text).unwrap();
    assert_eq!(p.points.len(), n);
    assert_eq!(p.sigma_mm.as_ref().map(Vec::len), Some(n));
    assert_eq!(
        p.points[123_456],
        Point3::new(123_456.5, (123_456 % 977) as f64, -((123_456 % 13) as f64 + 0.25))
    );
    // Line numbers count the comment and blank lines before them.
    let k = 123_456;
    assert_eq!(p.lines[k], k + 3 + 2 * (k / 50_000 + usize::from(k % 50_000 > 7)));
    // The first bad line is the one reported, wherever its chunk is.
    let mut bad: Vec<&str> = text.lines().collect();
    bad[150_000] = "1;2;x;0,1";
    bad[190_000] = "1;2;y;0,1";
    let e = read("big.csv", &(bad.join("\n") + "\n")).unwrap_err();
    assert_eq!(e, PointSetError::NotANumber { line: 150_001, column: 3, value: "x".into() });
}

/// The hostile probe of 2026-12-17 (each case read wrong values with exit
/// 0, or panicked).
#[test]
fn units_statements_are_whole_comments_known_units_and_agree() {
    // Free text with the word "unit" states nothing.
    for c in ["# Scanned by the metrology community in Ulm", "# Unit: M. Keller (QA)", "// unit in hall 3"] {
        let p = read("s.txt", &format!("{c}\n1 2 3\n")).unwrap();
        assert!(!p.units_stated && p.points[0] == Point3::new(1.0, 2.0, 3.0), "{c}");
    }
    // Units toolcal does not read are refused, never taken as mm or m.
    for t in [
        "x[µm],y[µm],z[µm]\n1,2,3\n",
        "# units: µm\n1 2 3\n",
        "X [cm],Y [cm],Z [cm]\n1,2,3\n",
        "# units: cm\n1 2 3\n",
    ] {
        assert!(matches!(read("s.csv", t), Err(PointSetError::UnknownUnits { .. })), "{t}");
    }
    // Statements that disagree are refused, naming both.
    for t in [
        "# units: m\nx_mm,y_mm,z_mm\n1,2,3\n",
        "x [mm],y [m],z [m]\n1,2,3\n",
        "# Units: mm\n1 2 3\n# unit m\n4 5 6\n",
        "x [m],y [m],z [m],sigma [mm]\n1,2,3,0.05\n",
    ] {
        let e = read("s.csv", t).unwrap_err();
        assert!(matches!(e, PointSetError::UnitsDisagree { .. }), "{t}: {e}");
    }
    let ply = "ply\nformat ascii 1.0\ncomment units cm\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
    assert!(matches!(read("a.ply", ply), Err(PointSetError::UnknownUnits { .. })));
}

#[test]
fn probe_findings_on_rows_and_binary_formats() {
    // A big text with non-ASCII comments: the parallel split lands inside a
    // character somewhere; it must not panic.
    let mut t = String::from("x,y,z\n");
    for i in 0..130_000 {
        t.push_str(&format!("{}.25,2.5,3.5 # für Öffnung\n", i % 1000));
    }
    assert_eq!(read("b.csv", &t).unwrap().points.len(), 130_000);
    // Named rows with commas between values and decimal commas inside.
    for r in ["P1,1,5,2,5\n", "P1,1,5,2,5,3,5\n"] {
        assert!(matches!(read("n.txt", r), Err(PointSetError::AmbiguousDecimalComma { .. })), "{r}");
    }
    assert!(read("n.txt", "P1,1.5,2.5,3.5,0.1\n").unwrap().sigma_mm.is_some());
    // A PLY property named twice would shift every record.
    let dup = "ply\nformat ascii 1.0\nelement vertex 1\nproperty double x\nproperty double nx\nproperty double x\nproperty double y\nproperty double z\nend_header\n1 0 1 2 3\n";
    let e = read("d.ply", dup).unwrap_err();
    assert!(e.to_string().contains("twice"), "{e}");
    // An E57 pose whose quaternion is not unit would scale the points.
    let bad = e57::Transform {
        rotation: e57::Quaternion { w: 2.0, x: 0.0, y: 0.0, z: 0.0 },
        translation: e57::Translation { x: 0.0, y: 0.0, z: 0.0 },
    };
    let bytes = e57_bytes(&[(&[[0.1, 0.2, 0.3]], Some(bad))]);
    let e = read_points("s.e57", &bytes, &ReadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("quaternion has norm 2"), "{e}");
}

#[test]
fn a_u_column_is_not_taken_for_sigma() {
    let p = read("n.csv", "x,y,z,u,v,w\n1,2,3,0.5,0.5,0.7\n").unwrap();
    assert!(p.sigma_mm.is_none());
    assert_eq!(p.warnings.len(), 1, "{:?}", p.warnings);
    let q = read("n.csv", "x,y,z,uncertainty\n1,2,3,0.05\n").unwrap();
    assert_eq!(q.sigma_mm.as_deref(), Some(&[0.05][..]));
}
