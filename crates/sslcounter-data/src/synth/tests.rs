//! Counts, splits, determinism and rendering of the synthetic generator.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::*;
use crate::counts::CountStats;
use crate::sample::{Dataset, Split};

fn check_dataset(d: &Dataset, cfg: &SynthConfig) {
    d.validate().unwrap();
    let box_ = cfg.scene_box().unwrap();
    for s in &d.samples {
        let (f, l) = (s.frame(), s.labels());
        assert_eq!(f.views.len(), cfg.rig.views_per_frame);
        for (v, vl) in f.views.iter().zip(&l.views) {
            // The view count is exactly the number of heads projecting inside the image.
            let projected = l.heads_world.iter().filter(|h| v.camera.project(h).is_ok()).count();
            assert_eq!(vl.count, projected, "frame {} view {}", f.id, v.camera_id);
            assert!(
                (vl.density.sum() - vl.count as f64).abs() < 1e-3,
                "density sum {} vs {}",
                vl.density.sum(),
                vl.count
            );
            assert_eq!((v.image.width, v.image.height), (cfg.width, cfg.height));
            let prior = v.depth_prior.as_ref().unwrap();
            assert!(prior.data.iter().all(|x| x.is_finite()));
            let depth = vl.depth.as_ref().unwrap();
            assert!(depth.data.iter().all(|x| x.is_finite() && *x >= 0.0));
        }
        let in_box = l.heads_world.iter().filter(|h| box_.contains(h)).count();
        if cfg.preset == Preset::Cvcs {
            assert!(l.scene_count <= in_box);
        } else {
            assert_eq!(l.scene_count, in_box);
        }
        assert!((l.volume_density.sum() - l.scene_count as f64).abs() < 1e-3);
        assert!((l.ground_density.sum() - l.scene_count as f64).abs() < 1e-3);
    }
}

/// The count distributions of a preset at a size, by simulation only (no rendering).
fn stats(preset: Preset, size: Size) -> CountStats {
    Generator::new(&SynthConfig::preset(preset, size, 0)).unwrap().count_stats()
}

#[test]
fn counts_vary_over_every_split_and_span_the_real_ranges() {
    // (preset, the real benchmark's range of people per frame).
    for (preset, [lo, hi]) in
        [(Preset::Pets, [20, 40]), (Preset::CityStreet, [40, 136]), (Preset::Cvcs, [90, 180])]
    {
        for size in [Size::Small, Size::Full] {
            let st = stats(preset, size);
            println!("{preset:?} {size:?}\n{}", st.table());
            for split in [Split::Train, Split::Val, Split::Test] {
                let c = st.get(split);
                assert!(c.scene.cv >= 0.2, "{preset:?} {size:?} {split:?}: scene counts {}", c.scene);
                assert!(c.view.cv >= 0.2, "{preset:?} {size:?} {split:?}: view counts {}", c.view);
            }
            // At full size the test split's mean lies inside the real range and its extremes
            // reach towards both ends.
            if size == Size::Full {
                let c = st.test.scene;
                let span = (hi - lo) as f64;
                assert!(c.mean > lo as f64 && c.mean < hi as f64, "{preset:?}: {c}");
                assert!((c.min as f64) < lo as f64 + 0.3 * span, "{preset:?}: {c}");
                assert!((c.max as f64) > hi as f64 - 0.3 * span, "{preset:?}: {c}");
            }
        }
    }
}

#[test]
fn people_arrive_and_leave_within_a_clip() {
    let g = Generator::new(&SynthConfig::preset(Preset::CityStreet, Size::Small, 0)).unwrap();
    // The first validation clip (10 frames; training clips have 4): the frames whose id
    // shares the clip prefix of the first validation frame.
    let first = (0..g.len()).find(|&i| g.plan[i].split == Split::Val).unwrap();
    let prefix = g.plan[first].id.rsplit_once("-t").unwrap().0.to_string() + "-t";
    let clip: Vec<usize> = (0..g.len()).filter(|&i| g.plan[i].id.starts_with(&prefix)).collect();
    assert!(clip.len() >= 5);
    let ids = |i: usize| g.plan[i].people.iter().map(|p| p.id).collect::<std::collections::BTreeSet<_>>();
    let (first, last) = (ids(clip[0]), ids(clip[clip.len() - 1]));
    assert!(last.difference(&first).count() > 0, "nobody arrived");
    assert!(first.difference(&last).count() > 0, "nobody left");
}

#[test]
fn counts_without_rendering_match_the_rendered_labels() {
    for preset in Preset::ALL {
        let cfg = SynthConfig::preset(preset, Size::Tiny, 2);
        let g = Generator::new(&cfg).unwrap();
        for i in 0..g.len() {
            let l = g.frame(i).unwrap();
            let (scene, views) = g.counts(i).unwrap();
            assert_eq!(scene, l.labels().scene_count, "{preset:?} frame {i}");
            let rendered: Vec<usize> = l.labels().views.iter().map(|v| v.count).collect();
            assert_eq!(views, rendered, "{preset:?} frame {i}");
        }
    }
}

#[test]
fn source_says_when_the_configuration_is_adjusted() {
    let preset = SynthConfig::preset(Preset::Pets, Size::Tiny, 4);
    let plain = Generator::new(&preset).unwrap().source();
    assert_eq!(plain, "sslcounter synthetic generator: preset pets size tiny seed 4");
    let wide = SynthConfig {
        frames: [6, 2, 1],
        split_mode: SplitMode::Clips { clips: [3, 1, 1] },
        ..preset.clone()
    };
    let text = Generator::new(&wide).unwrap().source();
    assert!(text.starts_with(&plain), "{text}");
    assert!(
        text.contains("frames (train, val, test) [6, 2, 1]") && text.contains("clips: [3, 1, 1]"),
        "{text}"
    );
    assert!(!text.contains("other fields"), "{text}");
    let noisy = SynthConfig { noise_sigma: 0.05, ..wide };
    assert!(Generator::new(&noisy).unwrap().source().ends_with(", and other fields"));
}

#[test]
fn clips_of_different_splits_are_disjoint() {
    for preset in Preset::ALL {
        let g = Generator::new(&SynthConfig::preset(preset, Size::Small, 0)).unwrap();
        let clip_of = |i: usize| g.plan[i].id.rsplit_once("-t").map(|(c, _)| c.to_string()).unwrap();
        let mut split_of_clip = std::collections::BTreeMap::new();
        for i in 0..g.len() {
            let split = g.plan[i].split;
            assert_eq!(
                *split_of_clip.entry(clip_of(i)).or_insert(split),
                split,
                "{preset:?}: clip in two splits"
            );
        }
        assert!(split_of_clip.len() >= 6, "{preset:?}: {} clips", split_of_clip.len());
    }
}

#[test]
fn every_tiny_preset_has_consistent_ground_truth() {
    for preset in Preset::ALL {
        let cfg = SynthConfig::preset(preset, Size::Tiny, 11);
        let d = generate(&cfg).unwrap();
        assert!(!d.samples.is_empty());
        check_dataset(&d, &cfg);
        // Cameras see people.
        let total: usize = d.samples.iter().flat_map(|s| s.labels().views.iter().map(|v| v.count)).sum();
        assert!(total > 0, "{preset:?}: no head in any view");
    }
}

#[test]
fn generation_is_deterministic() {
    let cfg = SynthConfig::preset(Preset::Pets, Size::Tiny, 5);
    let a = generate(&cfg).unwrap();
    let b = generate(&cfg).unwrap();
    for (x, y) in a.samples.iter().zip(&b.samples) {
        assert_eq!(x.frame().views[0].image, y.frame().views[0].image);
        assert_eq!(x.labels().heads_world, y.labels().heads_world);
        assert_eq!(x.frame().views[1].depth_prior, y.frame().views[1].depth_prior);
    }
    let c = generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 6)).unwrap();
    assert_ne!(a.samples[0].labels().heads_world, c.samples[0].labels().heads_world);
}

#[test]
fn consecutive_frames_are_correlated() {
    let cfg = SynthConfig::preset(Preset::CityStreet, Size::Small, 3);
    let g = Generator::new(&cfg).unwrap();
    // Consecutive frames of a training clip (4 frames, whose crowd drifts over 3 intervals)
    // and of a validation clip (10 frames, over 9): the same people, a step apart.
    let first_val = (0..g.len()).find(|&i| g.plan[i].split == Split::Val).unwrap();
    for (i, most) in [(0, 0.8), (first_val, 0.9)] {
        let (a, b) = (g.world(i).unwrap(), g.world(i + 1).unwrap());
        let steps: Vec<f64> = a
            .people
            .iter()
            .filter_map(|p| b.people.iter().find(|q| q.id == p.id).map(|q| (p.position - q.position).norm()))
            .collect();
        let stay = steps.len() as f64 / a.people.len() as f64;
        println!("frames {i}, {}: {} of {} people stay", i + 1, steps.len(), a.people.len());
        assert!(stay >= most, "frame {i}: only {stay:.2} of the people stay to the next frame");
        let mean_step = steps.iter().sum::<f64>() / steps.len() as f64;
        assert!(mean_step > 0.0 && mean_step < 1.5, "mean step {mean_step} m");
    }
}

#[test]
fn splits_follow_the_preset_layout() {
    let pets = Generator::new(&SynthConfig::preset(Preset::Pets, Size::Tiny, 1)).unwrap();
    let s = pets.splits();
    assert_eq!((s.train.len(), s.val.len(), s.test.len()), (2, 1, 1));
    let cvcs_cfg = SynthConfig::preset(Preset::Cvcs, Size::Tiny, 1);
    let cvcs = Generator::new(&cvcs_cfg).unwrap();
    assert_eq!(cvcs.scenes().len(), 3);
    let d = generate(&cvcs_cfg).unwrap();
    let scenes_of = |split: Split| {
        d.split(split).map(|f| f.frame().scene.clone()).collect::<std::collections::BTreeSet<_>>()
    };
    assert!(scenes_of(Split::Train).is_disjoint(&scenes_of(Split::Test)));
    assert!(scenes_of(Split::Train).is_disjoint(&scenes_of(Split::Val)));
    // Views are a per-item sample of the candidates.
    assert_eq!(d.samples[0].frame().views.len(), 5);
}

#[test]
fn parses_preset_and_size_names() {
    assert_eq!("citystreet".parse::<Preset>().unwrap(), Preset::CityStreet);
    assert_eq!("tiny".parse::<Size>().unwrap(), Size::Tiny);
    assert!("huge".parse::<Size>().is_err());
}
