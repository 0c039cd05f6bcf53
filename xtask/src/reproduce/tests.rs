//! Unit tests of the reproduction: data roots, profiles, statistics, the report.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use sslcounter_train::config::fnv1a_hex as fnv1a;
use sslcounter_train::TrainConfig;

use super::stats::{t_quantile_975, Aggregate, Paired};
use super::*;

#[test]
fn data_roots_are_benchmark_equals_directory() {
    let here = env!("CARGO_MANIFEST_DIR");
    let roots = parse_data_roots(&[format!("CityStreet={here}"), format!("pets={here}")]).unwrap();
    assert_eq!(roots.keys().collect::<Vec<_>>(), ["citystreet", "pets"]);
    assert_eq!(roots["citystreet"], PathBuf::from(here));
    for (bad, needle) in [
        (here.to_string(), "expected BENCHMARK=DIR"),
        (format!("mall={here}"), "unknown benchmark 'mall'"),
        ("cvcs=/no/such/dir".to_string(), "is not a directory"),
    ] {
        let err = parse_data_roots(&[bad]).unwrap_err().to_string();
        assert!(err.contains(needle), "{err}");
    }
    let twice = parse_data_roots(&[format!("cvcs={here}"), format!("cvcs={here}")]).unwrap_err();
    assert!(twice.to_string().contains("given twice"), "{twice}");
}

#[test]
fn an_import_from_another_root_is_not_reused() {
    let manifest = serde_json::json!({"source": "CityStreet layout at /data/CityStreet"});
    let dir = Path::new("results/cpu-real/data/citystreet-real");
    check_import_source(&manifest, Path::new("/data/CityStreet"), dir).unwrap();
    let err = check_import_source(&manifest, Path::new("/other/CityStreet"), dir).unwrap_err();
    assert!(err.to_string().contains("holds an earlier import"), "{err}");
    let synthetic = serde_json::json!({"source": "sslcounter synthetic generator: preset cvcs"});
    assert!(check_import_source(&synthetic, Path::new("/data/CityStreet"), dir).is_err());
}

/// A `--report-only` context of the `cpu` profile over `root`, without a binary.
fn report_context(root: &Path, check: bool) -> Context_ {
    Context_ {
        root: root.to_path_buf(),
        profile: Profile::named("cpu").unwrap(),
        binary: None,
        report_only: true,
        check,
        real_roots: BTreeMap::new(),
        jobs: 1,
    }
}

/// A finished cell of `variant` on `benchmark` with `seed`, on data of `data_hash`, whose
/// test predictions are `truth + offset` (so its scene MAE is `|offset|`).
fn fake_cell(benchmark: &str, variant: &Variant, seed: u64, data_hash: &str, offset: f64) -> CellResult {
    let profile = Profile::named("cpu").unwrap();
    let config = variant.config(&profile.base, seed);
    let pairs: Vec<(f64, f64)> =
        (0..6).map(|i| (20.0 + 3.0 * i as f64 + offset, 20.0 + 3.0 * i as f64)).collect();
    let eval = Evaluation::new(pairs.clone(), &[pairs]);
    CellResult {
        profile: "cpu".into(),
        benchmark: benchmark.into(),
        variant: *variant,
        seed,
        config_hash: config.hash(),
        config,
        late_fusion: (!variant.any_ssl()).then(|| eval.clone()),
        eval,
        train_seconds: 1.0,
        eval_seconds: 1.0,
        backend: "ndarray".into(),
        data: None,
        data_hash: Some(data_hash.into()),
        steps: Some(StepCounts { total: 10, supervised: 10 }),
        jobs: 1,
    }
}

#[test]
fn real_data_cells_are_named_and_matched_apart_from_synthetic_ones() {
    let hash = fnv1a(b"synthetic manifest");
    let synthetic = DataSet { dir: PathBuf::from("d"), hash: hash.clone(), real: None };
    let real = RealData { root: PathBuf::from("/data/CityStreet"), manifest_hash: fnv1a(b"manifest") };
    let imported = DataSet { dir: PathBuf::from("d"), hash: fnv1a(b"manifest"), real: Some(real.clone()) };
    assert_eq!(Context_::data_key("citystreet", &synthetic), format!("citystreet-{}", &hash[..8]));
    assert_eq!(Context_::data_key("citystreet", &imported), format!("citystreet-{}", real.tag()));
    assert_eq!(real.tag(), format!("real-{}", &fnv1a(b"manifest")[..8]));
    assert_ne!(fnv1a(b"manifest"), fnv1a(b"manifesu"));

    let cell = fake_cell("citystreet", &Variant::no_ssl(1.0), 0, &hash, 1.0);
    let text = serde_json::to_string(&CellResult { data: Some(real.clone()), ..cell.clone() }).unwrap();
    let back: CellResult = serde_json::from_str(&text).unwrap();
    assert_eq!(back.data, Some(real));
    // A cell of an earlier version (no data hash) reads, and is never taken for current data.
    let mut old: serde_json::Value = serde_json::to_value(&cell).unwrap();
    old.as_object_mut().unwrap().remove("data_hash");
    old.as_object_mut().unwrap().remove("steps");
    let old: CellResult = serde_json::from_value(old).unwrap();
    assert_eq!(old.data_hash, None);
}

#[test]
fn a_cell_named_by_the_legacy_config_hash_is_found_and_renamed() {
    let tmp = tempfile::tempdir().unwrap();
    let hash = fnv1a(b"pets twins");
    let mut ctx = report_context(tmp.path(), true);
    let data = DataSet { dir: ctx.data("pets"), hash: hash.clone(), real: None };
    let variant = Variant::no_ssl(1.0);
    let mut cell = fake_cell("pets", &variant, 2, &hash, 1.5);
    cell.config_hash = cell.config.legacy_hash();
    let canonical = ctx.cell_path("pets", &data, &variant, 2, &cell.config);
    let legacy = canonical.with_file_name(format!(
        "{}-{}-s2-{}.json",
        Context_::data_key("pets", &data),
        variant.label(),
        &cell.config.legacy_hash()[..8]
    ));
    assert_ne!(canonical, legacy);
    write_file(&legacy, &serde_json::to_string_pretty(&cell).unwrap()).unwrap();
    // --check reads it and writes nothing.
    let found = ctx.cached_cell("pets", &data, &variant, 2).unwrap().expect("found under the legacy name");
    assert_eq!(found.config_hash, cell.config.hash());
    assert!(legacy.exists() && !canonical.exists());
    // Otherwise it is renamed to the canonical hash, contents the same but for the hash.
    ctx.check = false;
    ctx.cached_cell("pets", &data, &variant, 2).unwrap().expect("found");
    assert!(!legacy.exists() && canonical.exists());
    let back: CellResult = serde_json::from_str(&std::fs::read_to_string(&canonical).unwrap()).unwrap();
    assert_eq!(back.config_hash, cell.config.hash());
    assert_eq!(back.eval.scene.mae, cell.eval.scene.mae);
    // A cell whose hash names another config is not taken.
    let other = TrainConfig { seed: 3, ..cell.config.clone() };
    std::fs::write(
        &canonical,
        serde_json::to_string(&CellResult { config_hash: other.hash(), ..cell }).unwrap(),
    )
    .unwrap();
    assert!(ctx.cached_cell("pets", &data, &variant, 2).unwrap().is_none());
}

#[test]
fn paired_intervals_and_verdicts() {
    let mk = |values: &[(u64, f64)]| Aggregate {
        seeds: values.len(),
        scene_mae: (0.0, 0.0),
        scene_nae: (0.0, 0.0),
        scene_bias: (0.0, 0.0),
        scene_r: None,
        per_view: vec![],
        scene_mae_by_seed: values.iter().copied().collect(),
    };
    // Differences 1.0, 1.2, 1.4 (seed 9 is in one row only and is not paired): mean 1.2,
    // sd 0.2, se 0.2 / sqrt(3); t(0.975, 2) = 4.303, so the interval is [0.70, 1.70].
    let better = mk(&[(0, 1.0), (1, 1.0), (2, 1.0), (9, 5.0)]);
    let worse = mk(&[(0, 2.0), (1, 2.2), (2, 2.4)]);
    let p = Paired::of(&better, &worse);
    assert_eq!(p.n, 3);
    assert!((p.mean - 1.2).abs() < 1e-12);
    assert!((p.se - 0.2 / 3f64.sqrt()).abs() < 1e-12);
    assert!((t_quantile_975(2) - 4.302_652_7).abs() < 1e-5);
    assert!((p.interval.0 - (1.2 - 4.302_652_7 * 0.2 / 3f64.sqrt())).abs() < 1e-5);
    assert_eq!(p.verdict(), "supported");
    // Differences 1, 2, 3: the same sign, but at n = 3 the interval [-0.48, 4.48] holds zero
    // (two standard errors would have called it).
    let wide = Paired::of(&better, &mk(&[(0, 2.0), (1, 3.0), (2, 4.0)]));
    assert_eq!(wide.verdict(), "cannot tell");
    assert!(wide.mean > 2.0 * wide.se);
    assert_eq!(Paired::of(&worse, &better).verdict(), "contradicted");
    // Same means, larger spread: cannot tell, and the seeds it would take.
    let noisy = mk(&[(0, 0.0), (1, 5.0), (2, 1.0)]);
    let q = Paired::of(&better, &noisy);
    assert_eq!(q.verdict(), "cannot tell");
    let n = q.seeds_to_decide().unwrap();
    let sd = q.se * 3f64.sqrt();
    assert!(t_quantile_975(n - 1) * sd / (n as f64).sqrt() < q.mean.abs());
    assert!(t_quantile_975(n - 2) * sd / ((n - 1) as f64).sqrt() >= q.mean.abs());
    assert_eq!(
        Paired::of(&mk(&[(0, 1.0)]), &mk(&[(0, 2.0)])).verdict(),
        "cannot tell (fewer than two paired seeds)"
    );
    // The normal limit.
    assert!((t_quantile_975(100_000) - 1.959_964).abs() < 1e-4);
}

#[test]
fn report_only_needs_no_binary_and_trains_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("results/cpu");
    let hash = fnv1a(b"pets twins");
    let ctx = report_context(tmp.path(), false);
    let data = DataSet { dir: ctx.data("pets"), hash: hash.clone(), real: None };
    let (base, ssl) = (Variant::no_ssl(1.0), Variant::ssl(1.0, false));
    let mut written = 0;
    for seed in ctx.profile.seeds.clone() {
        for (variant, offset) in [(base, 2.0 + seed as f64 * 0.1), (ssl, 1.0)] {
            let cell = fake_cell("pets", &variant, seed, &hash, offset);
            let path = ctx.cell_path("pets", &data, &variant, seed, &cell.config);
            write_file(&path, &serde_json::to_string(&cell).unwrap()).unwrap();
            written += 1;
        }
    }
    // A cell of other twins (another data hash) is not used, and not retrained.
    let other = DataSet { dir: ctx.data("pets"), hash: fnv1a(b"old twins"), real: None };
    let stale = fake_cell("pets", &base, 0, &other.hash, 9.0);
    write_file(
        &ctx.cell_path("pets", &other, &base, 0, &stale.config),
        &serde_json::to_string(&stale).unwrap(),
    )
    .unwrap();
    // Without the constant, the data or its recorded identity, the binary would be needed.
    let table1 = ["table1".to_string()];
    let report = Options { only: table1.to_vec(), report_only: true, ..Options::default() };
    let err = reproduce(tmp.path(), "cpu", report.clone()).unwrap_err();
    assert!(err.to_string().contains("--report-only was given no --binary"), "{err:#}");
    assert!(!dir.join("tables.md").exists());

    let constant = fake_cell("pets", &base, 0, &hash, 5.0).eval;
    write_file(&dir.join("constant-pets.json"), &serde_json::to_string(&constant).unwrap()).unwrap();
    let identity = DataIdentity {
        benchmark: "pets".into(),
        size: "small".into(),
        manifest_hash: hash,
        count_stats: serde_json::Value::Null,
        generator: ctx.preset_config("pets").unwrap(),
    };
    write_file(&ctx.identity_path("pets"), &serde_json::to_string(&identity).unwrap()).unwrap();
    let figure = dir.join("figures/pets/birds-eye.png");
    std::fs::create_dir_all(figure.parent().unwrap()).unwrap();
    std::fs::write(&figure, b"png").unwrap();
    // A seed outside the profile's is refused before anything runs, and so are seeds with a
    // report that trains nothing.
    let err = reproduce(tmp.path(), "cpu", Options { seeds: vec![0], ..report.clone() }).unwrap_err();
    assert!(err.to_string().contains("--report-only trains none"), "{err:#}");
    let train = Options { report_only: false, ..report.clone() };
    let err = reproduce(tmp.path(), "cpu", Options { seeds: vec![7], ..train }).unwrap_err();
    assert!(err.to_string().contains("--seeds 7: the cpu profile's seeds are [0, 1, 2, 3, 4]"), "{err:#}");
    assert!(!dir.join("tables.md").exists());
    // A check compares the docs' region, which only the full report fills: refused, unwritten.
    let err = reproduce(tmp.path(), "cpu", Options { check: true, ..report.clone() }).unwrap_err();
    assert!(err.to_string().contains("--check compares the generated region"), "{err:#}");
    assert!(!dir.join("tables.md").exists());
    reproduce(tmp.path(), "cpu", report).unwrap();
    let tables = std::fs::read_to_string(dir.join("tables.md")).unwrap();
    assert!(tables.contains("Table 1: PETS2009"), "{tables}");
    assert!(tables.contains("trained 0 new cells"), "{tables}");
    assert!(!dir.join("runs").exists() && !dir.join("data").exists());
    // The supervised-only row: MAE 2.2 on average over the 5 seeds; bias as signed; r = 1.
    assert!(tables.contains("| no SSL (supervised only, CountFormer-style) | 2.20 ± 0.16 | "), "{tables}");
    // The claim is paired over 5 seeds: differences 1.0 .. 1.4, supported.
    let claim =
        tables.lines().find(|l| l.contains("SSLCounter beats the supervised-only model (pets")).unwrap();
    assert!(claim.contains("| 5 | +1.20 |") && claim.contains("| supported |"), "{claim}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("tables.json")).unwrap()).unwrap();
    assert_eq!(json["cells"].as_array().unwrap().len(), written, "the other twins' cell is left out");
}

#[test]
fn twins_of_another_preset_and_their_cells_are_not_used() {
    let tmp = tempfile::tempdir().unwrap();
    let ctx = report_context(tmp.path(), false);
    let mut identity = DataIdentity {
        benchmark: "cvcs".into(),
        size: "small".into(),
        manifest_hash: fnv1a(b"cvcs twins"),
        count_stats: serde_json::Value::Null,
        generator: ctx.preset_config("cvcs").unwrap(),
    };
    let record = |identity: &DataIdentity| {
        write_file(&ctx.identity_path("cvcs"), &serde_json::to_string(identity).unwrap()).unwrap()
    };
    // A fresh clone: the record of twins the current preset makes names their cells' data.
    record(&identity);
    assert_eq!(ctx.dataset("cvcs").unwrap().hash, identity.manifest_hash);
    // A record of an older preset (here one training frame more per scene), or one from before
    // the generator was kept: no cell of it is used.
    let mut older =
        sslcounter_data::SynthConfig::preset(sslcounter_data::Preset::Cvcs, sslcounter_data::Size::Small, 0);
    older.frames[0] += 1;
    for generator in [serde_json::to_value(older).unwrap(), serde_json::Value::Null] {
        identity.generator = generator;
        record(&identity);
        assert_eq!(ctx.dataset("cvcs").unwrap().hash, "");
    }
    // A constant written beside cells of twins the record does not name as current is refused.
    let constant = fake_cell("cvcs", &Variant::no_ssl(1.0), 0, &identity.manifest_hash, 5.0).eval;
    write_file(&ctx.dir().join("constant-cvcs.json"), &serde_json::to_string(&constant).unwrap()).unwrap();
    let err = ctx.constant("cvcs").err().unwrap();
    assert!(err.to_string().contains("does not record as the current `cvcs` preset's"), "{err:#}");
    // Twins here whose manifest is not the one a current record names (here: a pull brought a
    // new preset and its record, the twins are the old preset's): without a binary the report
    // reads the record, a check refuses the twins, and nothing is removed.
    identity.generator = ctx.preset_config("cvcs").unwrap();
    record(&identity);
    assert_eq!(ctx.constant("cvcs").unwrap().scene.mae, constant.scene.mae);
    let manifest = ctx.data("cvcs").join("manifest.json");
    std::fs::create_dir_all(manifest.parent().unwrap()).unwrap();
    std::fs::write(&manifest, b"{}").unwrap();
    assert_eq!(ctx.dataset("cvcs").unwrap().hash, identity.manifest_hash);
    let err = report_context(tmp.path(), true).ensure_data("cvcs").err().unwrap();
    assert!(
        err.to_string().contains("its manifest's hash is") && err.to_string().contains("--check"),
        "{err:#}"
    );
    let err = ctx.ensure_data("cvcs").err().unwrap();
    assert!(err.to_string().contains("needs an `sslcounter` binary"), "{err:#}");
    assert!(manifest.exists());
    // The same twins, recorded as they are, are current: used, not regenerated.
    identity.manifest_hash = fnv1a(b"{}");
    record(&identity);
    assert_eq!(report_context(tmp.path(), true).dataset("cvcs").unwrap().hash, identity.manifest_hash);
}

#[test]
fn twins_a_binary_made_from_another_preset_are_refused_and_removed() {
    let tmp = tempfile::tempdir().unwrap();
    let ctx = Context_ { binary: Some(tmp.path().join("sslcounter")), ..report_context(tmp.path(), false) };
    let dir = ctx.data("pets");
    let file = dir.join(sslcounter_data::GENERATOR);
    let mut other =
        sslcounter_data::SynthConfig::preset(sslcounter_data::Preset::Pets, sslcounter_data::Size::Small, 0);
    other.frames[0] += 1;
    // An older binary writes no generator file; another checkout's binary another preset.
    for written in [None, Some(serde_json::to_string_pretty(&other).unwrap())] {
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("manifest.json"), b"{}").unwrap();
        if let Some(text) = &written {
            std::fs::write(&file, text).unwrap();
        }
        let err = ctx.check_generator("pets", &dir).unwrap_err().to_string();
        let says = if written.is_none() { "wrote no generator.json" } else { "another configuration" };
        assert!(err.contains(says) && err.contains("removed it"), "{err}");
        assert!(!dir.exists(), "the wrong twin is removed");
    }
    // The preset this xtask knows (as JSON; `sslcounter synth` itself is covered by the data
    // crate's writer test): kept.
    std::fs::create_dir_all(&dir).unwrap();
    let current = serde_json::to_string_pretty(&ctx.preset_config("pets").unwrap()).unwrap();
    std::fs::write(&file, current).unwrap();
    ctx.check_generator("pets", &dir).unwrap();
    assert!(file.exists());
}

#[test]
fn a_cells_training_time_is_the_one_its_last_checkpoint_records() {
    let tmp = tempfile::tempdir().unwrap();
    assert_eq!(recorded_train_seconds(tmp.path()), None, "no checkpoints");
    let checkpoint = |step: usize, timing: Option<&str>| {
        let dir = tmp.path().join(format!("checkpoints/step-{step:06}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("state.json"), r#"{"step": 1, "config_hash": "x", "model": "small"}"#)
            .unwrap();
        if let Some(text) = timing {
            std::fs::write(dir.join("timing.json"), text).unwrap();
        }
    };
    // A binary from before the timing file: none recorded.
    checkpoint(500, None);
    assert_eq!(recorded_train_seconds(tmp.path()), None);
    // The newest checkpoint's, not the first one listed.
    checkpoint(1000, Some(r#"{"train_seconds": 812.5}"#));
    checkpoint(900, Some(r#"{"train_seconds": 700.0}"#));
    assert_eq!(recorded_train_seconds(tmp.path()), Some(812.5));
    // The newest one records none (resumed from a checkpoint without it): none, not an older one.
    checkpoint(1500, None);
    assert_eq!(recorded_train_seconds(tmp.path()), None);
}

#[test]
fn the_generated_region_is_replaced_and_the_rest_kept() {
    let tmp = tempfile::tempdir().unwrap();
    let doc = tmp.path().join("reproduction.md");
    std::fs::write(&doc, format!("intro\n{REGION_BEGIN}\nold tables\n{REGION_END}\nafter\n")).unwrap();
    let md = "# Reproduction: profile `cpu`\n\nMeasured.\n\n## Table 1\n\n![figures/pets/a.png](figures/pets/a.png)\n";
    update_generated_region(&doc, md, "../results/cpu/").unwrap();
    let text = std::fs::read_to_string(&doc).unwrap();
    assert_eq!(
        text,
        format!(
            "intro\n{REGION_BEGIN}\n\nMeasured.\n\n#### Table 1\n\n\
             ![figures/pets/a.png](../results/cpu/figures/pets/a.png)\n\n{REGION_END}\nafter\n"
        )
    );
    // Idempotent, and a file without markers is left alone.
    update_generated_region(&doc, md, "../results/cpu/").unwrap();
    assert_eq!(std::fs::read_to_string(&doc).unwrap(), text);
    std::fs::write(&doc, "no markers\n").unwrap();
    update_generated_region(&doc, md, "../results/cpu/").unwrap();
    assert_eq!(std::fs::read_to_string(&doc).unwrap(), "no markers\n");
}

#[test]
fn the_check_passes_on_an_up_to_date_region_and_names_the_file_otherwise() {
    let tmp = tempfile::tempdir().unwrap();
    let doc = tmp.path().join("reproduction.md");
    let name = doc.display().to_string();
    let md = "# Reproduction: profile `cpu`\n\nMeasured.\n\n## Table 1\n\n![figures/pets/a.png](figures/pets/a.png)\n";
    let stale = format!("intro\n{REGION_BEGIN}\nold tables\n{REGION_END}\nafter\n");
    std::fs::write(&doc, &stale).unwrap();
    // Different: an error naming the file, and the file is not touched.
    let err = check_generated_region(&doc, md, "../results/cpu/").unwrap_err().to_string();
    assert!(err.contains(&name) && err.contains("differs"), "{err}");
    assert_eq!(std::fs::read_to_string(&doc).unwrap(), stale);
    // Equal: what the update writes passes the check.
    update_generated_region(&doc, md, "../results/cpu/").unwrap();
    check_generated_region(&doc, md, "../results/cpu/").unwrap();
    // Another report, or links relative to another place, differ again.
    let more = format!("{md}\nOne more line.\n");
    let err = check_generated_region(&doc, &more, "../results/cpu/").unwrap_err().to_string();
    assert!(err.contains(&name), "{err}");
    assert!(check_generated_region(&doc, md, "results/cpu/").is_err());
    // A file without the markers, or no file, fails too, named.
    std::fs::write(&doc, "no markers\n").unwrap();
    let err = check_generated_region(&doc, md, "../results/cpu/").unwrap_err().to_string();
    assert!(err.contains(&name) && err.contains("no generated region"), "{err}");
    let missing = tmp.path().join("missing.md");
    let err = format!("{:#}", check_generated_region(&missing, md, "../results/cpu/").unwrap_err());
    assert!(err.contains("missing.md"), "{err}");
}

#[test]
fn self_supervised_cells_below_full_labels_cap_their_unlabeled_steps() {
    let base = profile::Profile::named("cpu").unwrap().base;
    let at = |v: profile::Variant| v.config(&base, 0);
    let ssl_10 = at(profile::Variant::ssl(0.1, false));
    assert!(ssl_10.equal_supervised_updates);
    assert_eq!(ssl_10.max_unlabeled_per_labeled, Some(profile::UNLABELED_PER_LABELED));
    ssl_10.validate().unwrap();
    // The 100 % cells (shared with Tables 1-3) and the supervised-only cells are unchanged.
    assert_eq!(at(profile::Variant::ssl(1.0, false)).max_unlabeled_per_labeled, None);
    assert_eq!(at(profile::Variant::no_ssl(0.1)).max_unlabeled_per_labeled, None);
}
