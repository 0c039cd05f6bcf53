//! The report: tables.md and tables.json, the figures, the claims section, and the generated
//! region of docs/reproduction.md.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use sslcounter_bench::utc_now;
use sslcounter_train::Evaluation;

use super::cells::{CellResult, Context_};
use super::profile::Variant;
use super::spec::{Row, Source, Table, LABEL_FRACTIONS};
use super::stats::{aggregate, fmt_pm, Aggregate, Paired};
use super::{machine, path_str, write_file};

/// The benchmarks the figures are drawn for.
pub(crate) const FIGURE_BENCHMARKS: [&str; 2] = ["citystreet", "pets"];

/// The PNGs already under `figures/<benchmark>/` (what a report-only run links to), sorted.
pub(crate) fn existing_figures(out: &Path) -> Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    for benchmark in FIGURE_BENCHMARKS {
        let dir = out.join(benchmark);
        if !dir.is_dir() {
            continue;
        }
        for entry in std::fs::read_dir(&dir).with_context(|| format!("listing {}", dir.display()))? {
            let p = entry?.path();
            if p.extension().is_some_and(|e| e == "png") {
                found.push(p);
            }
        }
    }
    found.sort();
    Ok(found)
}

/// The qualitative figures: rendering panels and bird's-eye comparisons (paper Figures 2 and
/// 3) for the first test frame of `citystreet` and `pets`, from seed 0's 100 % runs.
pub(crate) fn make_figures(ctx: &Context_) -> Result<Vec<PathBuf>> {
    let out = ctx.dir().join("figures");
    for benchmark in FIGURE_BENCHMARKS {
        let seed = ctx.profile.seeds.first().copied().unwrap_or(0);
        let ssl = Variant::ssl(1.0, false);
        let base = Variant::no_ssl(1.0);
        let data = ctx.dataset(benchmark)?;
        ctx.cell(benchmark, &data, &ssl, seed)?;
        ctx.cell(benchmark, &data, &base, seed)?;
        // A committed cell whose run directory is gone (another machine, a cleaned checkout) is
        // trained again for its figure; a run that is there is only checked.
        eprintln!("figures {benchmark}: the seed {seed} runs of {} and {}", ssl.label(), base.label());
        let ssl_run = ctx.train(benchmark, &data, &ssl, seed)?;
        let base_run = ctx.train(benchmark, &data, &base, seed)?;
        let bench_out = out.join(benchmark);
        let stride = ctx.profile.render_stride.to_string();
        ctx.sslcounter(
            &[
                "render",
                "--data",
                path_str(&data.dir)?,
                "--run",
                path_str(&ssl_run)?,
                "--baseline",
                path_str(&base_run)?,
                "--view",
                "0",
                "--stride",
                &stride,
                "--out",
                path_str(&bench_out)?,
                "--backend",
                ctx.profile.backend,
            ],
            false,
        )?;
    }
    existing_figures(&out)
}

/// The generated region of a markdown file, between these two lines.
pub(crate) const REGION_BEGIN: &str =
    "<!-- reproduce-tables cpu: begin (written by `cargo xtask reproduce-tables`) -->";
pub(crate) const REGION_END: &str = "<!-- reproduce-tables cpu: end -->";

/// The markdown file, relative to the repository root, whose generated region shows the full
/// report of the synthetic `cpu` profile.
pub(crate) const REGION_DOC: &str = "docs/reproduction.md";

/// What makes the report's links (relative to `results/cpu/`) relative to [`REGION_DOC`].
pub(crate) const REGION_LINK_PREFIX: &str = "../results/cpu/";

/// `text` (the contents of the markdown file `doc`, named in errors) with the region between
/// [`REGION_BEGIN`] and [`REGION_END`] replaced by the report `md`: its title dropped, headings
/// two levels down, and its links to `figures/` prefixed with `prefix`, which makes them
/// relative to `doc` (`"../results/cpu/"` for a file in `docs/`). `None` when `text` has no
/// markers.
pub(crate) fn with_generated_region(
    doc: &Path,
    text: &str,
    md: &str,
    prefix: &str,
) -> Result<Option<String>> {
    let (Some(begin), Some(end)) = (text.find(REGION_BEGIN), text.find(REGION_END)) else {
        return Ok(None);
    };
    if end < begin {
        bail!("{}: `{REGION_END}` comes before `{REGION_BEGIN}`", doc.display());
    }
    let mut region = String::new();
    for line in md.lines().skip_while(|l| l.starts_with("# ") || l.is_empty()) {
        let line = match line.strip_prefix("## ") {
            Some(heading) => format!("#### {heading}"),
            None => line.replace("](figures/", &format!("]({prefix}figures/")),
        };
        region.push_str(&line);
        region.push('\n');
    }
    Ok(Some(format!("{}{REGION_BEGIN}\n\n{region}\n{}", &text[..begin], &text[end..])))
}

/// Replaces the generated region of the markdown file `doc` with the report `md` (see
/// [`with_generated_region`]). A file that is missing or has no markers is left as it is.
pub(crate) fn update_generated_region(doc: &Path, md: &str, prefix: &str) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(doc) else {
        return Ok(());
    };
    match with_generated_region(doc, &text, md, prefix)? {
        Some(updated) => write_file(doc, &updated),
        None => {
            eprintln!("{}: no generated region, not updated", doc.display());
            Ok(())
        }
    }
}

/// Checks, writing nothing, that the generated region of `doc` holds what
/// [`update_generated_region`] would write for the report `md`; an error naming the file when
/// it does not, or when the file or its markers are missing.
pub(crate) fn check_generated_region(doc: &Path, md: &str, prefix: &str) -> Result<()> {
    let text = std::fs::read_to_string(doc).with_context(|| format!("reading {}", doc.display()))?;
    let Some(expected) = with_generated_region(doc, &text, md, prefix)? else {
        bail!("{}: no generated region (`{REGION_BEGIN}` ... `{REGION_END}`)", doc.display());
    };
    if expected != text {
        bail!(
            "{}: the generated region differs from the report of the cells on disk; run `cargo \
             xtask reproduce-tables --profile cpu --report-only` and commit the result",
            doc.display()
        );
    }
    Ok(())
}

/// A table row's aggregate over the seeds whose cells are on disk (`None` when there are none).
type Lookup<'a> = dyn Fn(&str, &Source) -> Option<Aggregate> + 'a;

/// Writes `tables.md`, `tables.json` and the docs' generated region from the cells on disk (or,
/// with `--check`, compares that region and writes nothing).
pub(crate) fn write_report(
    ctx: &Context_,
    tables: &[Table],
    cells: &BTreeMap<(String, String, u64), CellResult>,
    constants: &BTreeMap<String, Evaluation>,
    figures: &[PathBuf],
    ran: usize,
    seconds: f64,
) -> Result<()> {
    let p = &ctx.profile;
    let lookup = |benchmark: &str, source: &Source| -> Option<Aggregate> {
        match source {
            Source::Constant => constants.get(benchmark).map(|e| aggregate(&[(0, e)])),
            Source::Run(v) | Source::LateFusion(v) => {
                let evals: Vec<(u64, &Evaluation)> = p
                    .seeds
                    .iter()
                    .filter_map(|s| cells.get(&(benchmark.to_string(), v.label(), *s)))
                    .filter_map(|c| match source {
                        Source::LateFusion(_) => c.late_fusion.as_ref().map(|e| (c.seed, e)),
                        _ => Some((c.seed, &c.eval)),
                    })
                    .collect();
                (!evals.is_empty()).then(|| aggregate(&evals))
            }
        }
    };
    let mut md = report_intro(ctx);
    // When, how long and on which machine: in tables.md only, so that the generated region of
    // the docs is the same for the same cells (what `--check` compares).
    let stamp_at = md.len();
    let stamp = report_stamp(cells, ran, seconds);
    let mut json_tables = Vec::new();
    for t in tables {
        let (text, json) = table_section(ctx, t, &lookup);
        md.push_str(&text);
        json_tables.push(json);
    }
    md.push_str(&claims(&lookup));
    if !figures.is_empty() {
        md.push_str("## Figures\n\n");
        for f in figures {
            let rel = f.strip_prefix(ctx.dir()).unwrap_or(f);
            md.push_str(&format!("![{}]({})\n\n", rel.display(), rel.display()));
        }
    }
    let doc = ctx.root.join(REGION_DOC);
    if ctx.check {
        // `reproduce` refused a check of any other report.
        check_generated_region(&doc, &md, REGION_LINK_PREFIX)?;
        println!("{}: the generated region is up to date", doc.display());
        return Ok(());
    }
    let mut report = md.clone();
    report.insert_str(stamp_at, &stamp);
    let dir = ctx.dir();
    std::fs::create_dir_all(&dir)?;
    write_file(&dir.join("tables.md"), &report)?;
    if ctx.report_in_docs(tables.len()) {
        update_generated_region(&doc, &md, REGION_LINK_PREFIX)?;
    }
    let cells_json: Vec<&CellResult> = cells.values().collect();
    write_file(
        &dir.join("tables.json"),
        &serde_json::to_string_pretty(&serde_json::json!({
            "profile": p.name, "size": p.size, "model": p.base.model, "steps": p.base.steps,
            "seeds": p.seeds, "backend": p.backend, "machine": machine(),
            "tables": json_tables, "cells": cells_json, "constant": constants,
        }))?,
    )?;
    println!("wrote {} and tables.json", dir.join("tables.md").display());
    Ok(())
}

/// The report's title and the paragraph on what was run (data, model, steps, seeds, backend)
/// and how to read it.
fn report_intro(ctx: &Context_) -> String {
    let p = &ctx.profile;
    let data_text = if ctx.real_roots.is_empty() {
        format!("Synthetic presets at size `{}`", p.size)
    } else {
        let real: Vec<String> = ctx
            .real_roots
            .iter()
            .map(|(b, root)| format!("`{b}` the real dataset at `{}`", root.display()))
            .collect();
        format!(
            "Data: {} (imported with `sslcounter import` at the image width and density grids of \
             the synthetic size `{}`); other benchmarks: their synthetic presets at that size; \
             throughout",
            real.join(", "),
            p.size
        )
    };
    let paper_text = if ctx.real_roots.is_empty() {
        "ours come from the synthetic presets that imitate them, so compare directions, not values"
    } else {
        "on real data ours differ from them in model size, training length and image resolution"
    };
    format!(
        "# Reproduction: profile `{}`\n\n{data_text}, model `{}`, {} steps per run, seeds {:?}, \
         backend `{}`. Every number is the test split's, as mean ± standard deviation over the seeds \
         (no ± with one seed). Self-supervised runs make the supervised-only run's {} supervised \
         updates (same labeled frames, order and rays per seed) and their unlabeled steps besides. \
         Bias is the mean signed error of the scene count (predicted - true), r Pearson's \
         correlation of predicted and true scene counts over the test frames. Paper columns are the numbers the paper reports **on the real datasets**; \
         {paper_text}.\n\n",
        p.name,
        p.base.model,
        p.base.steps,
        p.seeds,
        p.backend,
        p.base.steps,
    )
}

/// The line of `tables.md` on when, in how long and on which machine it was written.
fn report_stamp(cells: &BTreeMap<(String, String, u64), CellResult>, ran: usize, seconds: f64) -> String {
    // From +0.0: an empty float sum is -0.0, which would print as "-0 s".
    let train_total: f64 = cells.values().fold(0.0, |t, c| t + c.train_seconds + c.eval_seconds);
    let most_jobs = cells.values().map(|c| c.jobs).max().unwrap_or(1);
    let overlap = if most_jobs > 1 {
        format!(" (up to {most_jobs} cells trained at once, so these times overlap)")
    } else {
        String::new()
    };
    format!(
        "Written {}. This invocation trained {ran} new cells and took {seconds:.0} s; the {} cells \
         used took {train_total:.0} s of training and evaluation in all{overlap}. Machine: {}.\n\n",
        utc_now(),
        cells.len(),
        machine()
    )
}

/// One table in Markdown (a row per method: scene MAE, NAE, bias, r, per-view columns where the
/// table has them, the paper's number) and in JSON.
fn table_section(ctx: &Context_, t: &Table, lookup: &Lookup) -> (String, serde_json::Value) {
    let source =
        if ctx.real_roots.contains_key(t.benchmark) { " (real data)" } else { " (synthetic stand-in)" };
    let mut md = format!("## {}{source}\n\n", t.title);
    let views = if t.per_view {
        t.rows
            .iter()
            .filter_map(|r| lookup(t.benchmark, &r.source))
            .map(|a| a.per_view.len())
            .max()
            .unwrap_or(0)
    } else {
        0
    };
    let mut header = "| method | scene MAE | scene NAE | bias | r |".to_string();
    for v in 0..views {
        header.push_str(&format!(" C{} MAE/NAE |", v + 1));
    }
    header.push_str(" paper (real data) MAE/NAE |\n");
    md.push_str(&header);
    md.push_str(&format!("|---|---:|---:|---:|---:|{}---:|\n", "---:|".repeat(views)));
    let mut json_rows = Vec::new();
    for r in &t.rows {
        let agg = lookup(t.benchmark, &r.source);
        md.push_str(&table_row(r, agg.as_ref(), views));
        json_rows.push(serde_json::json!({ "method": r.name, "ours": agg, "paper_real_data": r.paper }));
    }
    md.push('\n');
    let json =
        serde_json::json!({ "id": t.id, "title": t.title, "benchmark": t.benchmark, "rows": json_rows });
    (md, json)
}

/// One method's line of a table, `views` per-view columns wide ("not run" without cells).
fn table_row(r: &Row, agg: Option<&Aggregate>, views: usize) -> String {
    let paper = match r.paper {
        Some((mae, Some(nae))) => format!("{mae:.2}/{nae:.3}"),
        Some((mae, None)) => format!("{mae:.2}/-"),
        None => "-".into(),
    };
    let Some(a) = agg else {
        return format!("| {} | not run | | | |{} {paper} |\n", r.name, " |".repeat(views));
    };
    let r_text = a.scene_r.map_or("-".into(), |r| fmt_pm(r, 2, a.seeds));
    let mut line = format!(
        "| {} | {} | {} | {} | {r_text} |",
        r.name,
        fmt_pm(a.scene_mae, 2, a.seeds),
        fmt_pm(a.scene_nae, 3, a.seeds),
        fmt_pm(a.scene_bias, 2, a.seeds),
    );
    for v in 0..views {
        match a.per_view.get(v) {
            Some((mae, nae)) => line.push_str(&format!(" {:.2}/{:.3} |", mae.0, nae.0)),
            None => line.push_str(" - |"),
        }
    }
    line.push_str(&format!(" {paper} |\n"));
    line
}

/// The claims section: each qualitative claim of the paper, the measured difference of scene
/// MAE (positive: the claim's direction) with its standard error, and a verdict.
pub(crate) fn claims(lookup: &Lookup) -> String {
    let mut md = String::from(
        "## Claims\n\nFor each claim of the paper, paired by seed (the two runs of a seed share the \
         labeled frames, initial weights and supervised rays): the mean over seeds of the scene-MAE \
         difference in the claim's direction (positive: the claim's better method is better here), \
         its standard error, the Student-t 95 % interval (n - 1 degrees of freedom) and the verdict: \
         supported when the interval excludes zero in the claim's direction, contradicted when it \
         excludes zero the other way, else cannot tell. The last column is the number of seeds at \
         which the observed mean and spread would decide it.\n\n\
         | claim | seeds | difference | std. error | 95 % interval | verdict | seeds to decide |\n\
         |---|---:|---:|---:|---|---|---:|\n",
    );
    for (name, b, better, worse) in claim_list() {
        match (lookup(b, &better), lookup(b, &worse)) {
            (Some(x), Some(y)) => md.push_str(&claim_row(&name, &Paired::of(&x, &y))),
            _ => md.push_str(&format!("| {name} | | | | | not run (select its tables) | |\n")),
        }
    }
    md.push('\n');
    md
}

/// The paper's claims: `(claim, benchmark, the run it says is better, the run it says is worse)`.
fn claim_list() -> Vec<(String, &'static str, Source, Source)> {
    use Source::Run;
    let v = Variant::no_ssl;
    let ssl = Variant::ssl;
    let t = Variant::terms;
    let mut list: Vec<(String, &str, Source, Source)> = Vec::new();
    for b in ["citystreet", "cvcs"] {
        for f in LABEL_FRACTIONS {
            let pct = (f * 100.0).round();
            list.push((
                format!("SSL beats no SSL at {pct} % labels ({b})"),
                b,
                Run(ssl(f, false)),
                Run(v(f)),
            ));
        }
        list.push((
            format!("SSL on validation too beats SSL on training only, 100 % ({b})"),
            b,
            Run(ssl(1.0, true)),
            Run(ssl(1.0, false)),
        ));
        list.push((
            format!("the depth term adds ({b}, 70 %)"),
            b,
            Run(t(0.7, true, false, false)),
            Run(v(0.7)),
        ));
        list.push((
            format!("the density term adds to depth ({b}, 70 %)"),
            b,
            Run(t(0.7, true, true, false)),
            Run(t(0.7, true, false, false)),
        ));
        list.push((
            format!("the colour term adds to depth + density ({b}, 70 %)"),
            b,
            Run(ssl(0.7, false)),
            Run(t(0.7, true, true, false)),
        ));
    }
    for b in ["pets", "citystreet", "cvcs"] {
        list.push((
            format!("SSLCounter beats the supervised-only model ({b}, 100 %)"),
            b,
            Run(ssl(1.0, false)),
            Run(v(1.0)),
        ));
    }
    list
}

/// One claim's row of the claims table.
fn claim_row(name: &str, p: &Paired) -> String {
    let num = |x: f64, digits: usize| if x.is_finite() { format!("{x:.digits$}") } else { "-".into() };
    let interval = if p.interval.0.is_finite() {
        format!("[{:+.2}, {:+.2}]", p.interval.0, p.interval.1)
    } else {
        "-".into()
    };
    let decide = match (p.verdict(), p.seeds_to_decide()) {
        ("supported" | "contradicted", _) => "decided".into(),
        (_, Some(n)) => n.to_string(),
        (_, None) => "-".into(),
    };
    format!(
        "| {name} | {} | {:+.2} | {} | {interval} | {} | {decide} |\n",
        p.n,
        p.mean,
        num(p.se, 2),
        p.verdict()
    )
}
