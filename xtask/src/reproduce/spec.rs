//! The paper's six tables as rows: a name, how the row is computed, and the paper's number.

use super::profile::Variant;

/// A row of a table: a name, how it is computed, and the paper's number for the same row.
#[derive(Debug, Clone)]
pub(crate) struct Row {
    pub(crate) name: String,
    pub(crate) source: Source,
    /// The paper's scene MAE / NAE for this row, on the real dataset.
    pub(crate) paper: Option<(f64, Option<f64>)>,
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum Source {
    /// The constant baseline (mean training count; all labels).
    Constant,
    /// A trained variant.
    Run(Variant),
    /// The late-fusion baseline built on a supervised-only variant.
    LateFusion(Variant),
}

#[derive(Debug, Clone)]
pub(crate) struct Table {
    pub(crate) id: &'static str,
    pub(crate) title: String,
    pub(crate) benchmark: &'static str,
    /// Whether per-camera columns are shown (not for CVCS, whose views are sampled per frame).
    pub(crate) per_view: bool,
    pub(crate) rows: Vec<Row>,
}

pub(crate) fn row(name: &str, source: Source, paper: Option<(f64, Option<f64>)>) -> Row {
    Row { name: name.into(), source, paper }
}

/// The labeled fractions of Tables 4 and 5 (the paper's 70 % and 100 %, and 10 % and 30 %).
pub(crate) const LABEL_FRACTIONS: [f64; 4] = [0.1, 0.3, 0.7, 1.0];

/// The six tables, with the paper's numbers (reported on the real datasets).
pub(crate) fn tables() -> Vec<Table> {
    use Source::*;
    let v = Variant::no_ssl;
    let benchmark_table = |id, title: &str, benchmark, per_view, paper: [(f64, Option<f64>); 3]| Table {
        id,
        title: title.into(),
        benchmark,
        per_view,
        rows: vec![
            row("constant (mean training count)", Constant, None),
            row("late fusion (MVMS-style)", LateFusion(v(1.0)), Some(paper[0])),
            row("no SSL (supervised only, CountFormer-style)", Run(v(1.0)), Some(paper[1])),
            row("SSLCounter (SSL on training)", Run(Variant::ssl(1.0, false)), Some(paper[2])),
        ],
    };
    let labels_table = |id, title: &str, benchmark, paper: [(f64, f64); 5]| {
        let p = |i: usize| Some((paper[i].0, Some(paper[i].1)));
        let mut rows = Vec::new();
        // The paper reports 70 % and 100 %; 10 % and 30 % ask its label-efficiency question
        // further down.
        for f in LABEL_FRACTIONS {
            let pct = (f * 100.0).round();
            let (no, on_train, on_val) = match pct as u32 {
                70 => (p(0), p(1), None),
                100 => (p(2), p(3), p(4)),
                _ => (None, None, None),
            };
            rows.push(row(&format!("{pct} %, no SSL"), Run(v(f)), no));
            rows.push(row(&format!("{pct} %, SSL on training"), Run(Variant::ssl(f, false)), on_train));
            if pct >= 70.0 {
                rows.push(row(
                    &format!("{pct} %, SSL on training + validation"),
                    Run(Variant::ssl(f, true)),
                    on_val,
                ));
            }
        }
        Table { id, title: title.into(), benchmark, per_view: false, rows }
    };
    let terms_rows = |paper: [(f64, f64); 4]| {
        vec![
            row("none", Run(v(0.7)), Some((paper[0].0, Some(paper[0].1)))),
            row("depth", Run(Variant::terms(0.7, true, false, false)), Some((paper[1].0, Some(paper[1].1)))),
            row(
                "depth + density",
                Run(Variant::terms(0.7, true, true, false)),
                Some((paper[2].0, Some(paper[2].1))),
            ),
            row(
                "depth + density + colour",
                Run(Variant::ssl(0.7, false)),
                Some((paper[3].0, Some(paper[3].1))),
            ),
        ]
    };
    vec![
        benchmark_table(
            "table1",
            "Table 1: PETS2009, `pets`",
            "pets",
            true,
            [(3.49, Some(0.124)), (0.74, Some(0.030)), (1.13, Some(0.041))],
        ),
        benchmark_table(
            "table2",
            "Table 2: CityStreet, `citystreet`",
            "citystreet",
            true,
            [(7.36, Some(0.096)), (4.72, Some(0.058)), (3.97, Some(0.051))],
        ),
        benchmark_table(
            "table3",
            "Table 3: CVCS, `cvcs`, cross-scene test",
            "cvcs",
            false,
            [(9.30, Some(0.080)), (4.79, Some(0.039)), (4.01, Some(0.032))],
        ),
        labels_table(
            "table4",
            "Table 4: labels and where SSL runs, `citystreet`",
            "citystreet",
            [(7.17, 0.095), (5.48, 0.071), (4.72, 0.058), (3.97, 0.051), (2.81, 0.034)],
        ),
        labels_table(
            "table5",
            "Table 5: labels and where SSL runs, `cvcs`",
            "cvcs",
            [(8.17, 0.072), (5.02, 0.043), (4.79, 0.039), (4.01, 0.032), (2.97, 0.024)],
        ),
        Table {
            id: "table6",
            title: "Table 6: SSL regularisers added one at a time (70 % labels), `citystreet`".into(),
            benchmark: "citystreet",
            per_view: false,
            rows: terms_rows([(7.17, 0.095), (6.71, 0.092), (5.72, 0.075), (5.48, 0.071)]),
        },
        Table {
            id: "table6-cvcs",
            title: "Table 6 (continued): SSL regularisers added one at a time (70 % labels), `cvcs`".into(),
            benchmark: "cvcs",
            per_view: false,
            rows: terms_rows([(8.17, 0.072), (7.63, 0.069), (5.80, 0.051), (5.02, 0.043)]),
        },
    ]
}
