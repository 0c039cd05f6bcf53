//! The generator: clips laid out over splits, crowds simulated, frames rendered on demand.

use nalgebra::{Point2, Point3};
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sslcounter_geometry::Rejection;

use super::config::{Preset, SplitMode, SynthConfig};
use super::crowd::{Crowd, CrowdParams};
use super::prior::depth_prior;
use super::raycast::{head_occluded, render_view};
use super::scene::{build_scene, SynthScene};
use super::world;
use super::world::{sub_seed, Occluder, World};
use crate::counts::CountStats;
use crate::density::{ground_density, image_density, volume_density};
use crate::error::DataError;
use crate::sample::{Dataset, Frame, HeadObservation, LabeledFrame, Labels, Split, Splits, View, ViewLabels};

/// One planned frame: where and when, and who is where.
#[derive(Debug, Clone)]
pub(crate) struct PlannedFrame {
    pub(super) id: String,
    pub(super) scene: usize,
    pub(super) time_index: u32,
    pub(super) split: Split,
    pub(super) people: Vec<world::Person>,
}

/// A prepared generator: scenes built and crowds simulated; frames are rendered on demand.
#[derive(Debug, Clone)]
pub struct Generator {
    pub(super) config: SynthConfig,
    pub(super) scenes: Vec<SynthScene>,
    pub(super) plan: Vec<PlannedFrame>,
}

/// Seconds of simulation before a clip's first frame, so that groups are under way.
pub(crate) const WARMUP_S: f64 = 20.0;

/// A clip: its scene index, split and number of frames.
pub(crate) type Clip = (usize, Split, usize);

/// The scenes' splits and the clips of a configuration, in generation order.
pub(crate) fn clip_layout(config: &SynthConfig) -> (Vec<Split>, Vec<Clip>) {
    const SPLITS: [Split; 3] = [Split::Train, Split::Val, Split::Test];
    // `frames` frames cut into `n` clips, the first ones a frame longer; empty clips dropped.
    let cut = |frames: usize, n: usize| {
        let n = n.max(1);
        (0..n).map(move |c| frames / n + usize::from(c < frames % n)).filter(|&f| f > 0)
    };
    match config.split_mode {
        SplitMode::Clips { clips } => {
            let out = SPLITS
                .into_iter()
                .enumerate()
                .flat_map(|(si, split)| cut(config.frames[si], clips[si]).map(move |f| (0, split, f)))
                .collect();
            (vec![Split::Train], out)
        }
        SplitMode::Temporal => (
            vec![Split::Train],
            SPLITS.into_iter().zip(config.frames).filter(|(_, n)| *n > 0).map(|(s, n)| (0, s, n)).collect(),
        ),
        SplitMode::CrossScene { scenes, clips_per_scene } => {
            let mut splits = Vec::new();
            let mut out = Vec::new();
            for (si, split) in SPLITS.into_iter().enumerate() {
                for _ in 0..scenes[si] {
                    out.extend(cut(config.frames[si], clips_per_scene).map(|f| (splits.len(), split, f)));
                    splits.push(split);
                }
            }
            (splits, out)
        }
    }
}

/// Each clip's crowd size at its start and end (people in the box). Within a split the start
/// sizes are stratified over the `people` range (clip `i` of `n`, in a seeded order, draws from
/// the `i`-th of `n` equal parts), so a split's clips span the range; the end lies within
/// `clip_drift` of the range from the start.
pub(crate) fn clip_targets(config: &SynthConfig, clips: &[Clip]) -> Vec<(f64, f64)> {
    let (lo, hi) = (config.people[0] as f64, config.people[1] as f64);
    let span = hi - lo;
    let mut targets = vec![(lo, lo); clips.len()];
    for (si, split) in [Split::Train, Split::Val, Split::Test].into_iter().enumerate() {
        let members: Vec<usize> = (0..clips.len()).filter(|&c| clips[c].1 == split).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(config.seed, 3_000 + si as u64));
        let mut strata: Vec<usize> = (0..members.len()).collect();
        strata.shuffle(&mut rng);
        for (&c, &stratum) in members.iter().zip(&strata) {
            let u = (stratum as f64 + rng.random_range(0.0..1.0)) / members.len() as f64;
            let start = lo + u * span;
            let drift = config.clip_drift * span * rng.random_range(-1.0..1.0);
            targets[c] = (start, (start + drift).clamp(lo, hi));
        }
    }
    targets
}

impl Generator {
    /// Builds the scenes and simulates every clip (cheap next to rendering).
    pub fn new(config: &SynthConfig) -> Result<Self, DataError> {
        config.validate()?;
        let (scene_splits, clips) = clip_layout(config);
        let scenes =
            (0..scene_splits.len()).map(|i| build_scene(config, i)).collect::<Result<Vec<_>, _>>()?;
        let targets = clip_targets(config, &clips);
        let continuous = matches!(config.split_mode, SplitMode::Temporal);
        let mut plan = Vec::new();
        let mut running: Option<(Crowd, u32)> = None;
        for (clip_index, (&(scene, split, frames), &(start, end))) in clips.iter().zip(&targets).enumerate() {
            let s = &scenes[scene];
            let b = &s.scene_box;
            let m = config.walk_margin_m;
            let walkers = |size: f64| size.round().max(1.0) as usize;
            let (mut crowd, mut time) = match running.take().filter(|_| continuous) {
                Some(state) => state,
                None => {
                    let rng = ChaCha8Rng::seed_from_u64(sub_seed(config.seed, 2_000 + clip_index as u64));
                    let params = CrowdParams {
                        count: walkers(start),
                        area: (Point2::new(b.min.x - m, b.min.y - m), Point2::new(b.max.x + m, b.max.y + m)),
                        hotspots: s.hotspots.clone(),
                        hotspot_probability: 0.45,
                        max_group: 8,
                        mean_stay_s: config.mean_stay_s,
                    };
                    let obstacles = s.world.occluders.iter().filter_map(Occluder::footprint).collect();
                    let mut crowd = Crowd::new(params, obstacles, 0, rng);
                    crowd.advance(WARMUP_S);
                    (crowd, 0)
                }
            };
            for f in 0..frames {
                let id = if continuous {
                    format!("{}-t{time:05}", s.name)
                } else {
                    format!("{}-c{clip_index:02}-t{time:05}", s.name)
                };
                plan.push(PlannedFrame { id, scene, time_index: time, split, people: crowd.people() });
                let progress = (f + 1) as f64 / frames.max(2).saturating_sub(1) as f64;
                crowd.set_target(walkers(start + (end - start) * progress.min(1.0)));
                crowd.advance(config.frame_interval_s);
                time += 1;
            }
            running = Some((crowd, time));
        }
        Ok(Self { config: config.clone(), scenes, plan })
    }

    /// The scene and camera indices of frame `index`'s views: all cameras, or the frame's seeded
    /// sample of `views_per_frame` of them.
    fn chosen_views(&self, index: usize, scene: &SynthScene) -> Vec<usize> {
        let cfg = &self.config;
        if cfg.rig.views_per_frame < scene.cameras.len() {
            let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(cfg.seed, 1_000_000 + index as u64));
            let all: Vec<usize> = (0..scene.cameras.len()).collect();
            let mut pick: Vec<usize> =
                all.choose_multiple(&mut rng, cfg.rig.views_per_frame).copied().collect();
            pick.sort_unstable();
            pick
        } else {
            (0..scene.cameras.len()).collect()
        }
    }

    /// Frame `index`'s scene count and per-view counts (by the rules of the module docs),
    /// computed from the simulation and the cameras, without rendering.
    pub fn counts(&self, index: usize) -> Option<(usize, Vec<usize>)> {
        let p = self.plan.get(index)?;
        let scene = &self.scenes[p.scene];
        let heads: Vec<Point3<f64>> = p.people.iter().map(|q| q.head_centre()).collect();
        let chosen = self.chosen_views(index, scene);
        let inside: Vec<Vec<bool>> = chosen
            .iter()
            .map(|&ci| heads.iter().map(|h| scene.cameras[ci].1.project(h).is_ok()).collect())
            .collect();
        let views = inside.iter().map(|v| v.iter().filter(|&&x| x).count()).collect();
        let scene_count = (0..heads.len())
            .filter(|&k| {
                scene.scene_box.contains(&heads[k])
                    && (self.config.preset != Preset::Cvcs || inside.iter().any(|v| v[k]))
            })
            .count();
        Some((scene_count, views))
    }

    /// The distribution of scene and per-view counts over each split, without rendering.
    pub fn count_stats(&self) -> CountStats {
        let pairs: Vec<(Split, (usize, Vec<usize>))> = (0..self.plan.len())
            .into_par_iter()
            .filter_map(|i| Some((self.plan[i].split, self.counts(i)?)))
            .collect();
        CountStats::from_frames(
            pairs.iter().map(|(split, (scene, views))| (*split, *scene, views.as_slice())),
        )
    }

    /// The configuration.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The scenes.
    pub fn scenes(&self) -> &[SynthScene] {
        &self.scenes
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.plan.len()
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.plan.is_empty()
    }

    /// The split of frame `index`.
    pub fn split_of(&self, index: usize) -> Option<Split> {
        self.plan.get(index).map(|p| p.split)
    }

    /// The splits of all frames, as dataset indices.
    pub fn splits(&self) -> Splits {
        let mut s = Splits::default();
        for (i, p) in self.plan.iter().enumerate() {
            match p.split {
                Split::Train => s.train.push(i),
                Split::Val => s.val.push(i),
                Split::Test => s.test.push(i),
            }
        }
        s
    }

    /// The world of frame `index` (static content plus that instant's people).
    pub fn world(&self, index: usize) -> Option<World> {
        let p = self.plan.get(index)?;
        let mut w = self.scenes[p.scene].world.clone();
        w.people = p.people.clone();
        Some(w)
    }

    /// Renders frame `index` with its labels.
    pub fn frame(&self, index: usize) -> Result<LabeledFrame, DataError> {
        let p = self
            .plan
            .get(index)
            .ok_or_else(|| DataError::config("frame index", format!("{index} >= {}", self.plan.len())))?;
        let scene = &self.scenes[p.scene];
        let mut world = scene.world.clone();
        world.people = p.people.clone();
        let cfg = &self.config;
        let frame_seed = sub_seed(cfg.seed, 1_000_000 + index as u64);
        let chosen = self.chosen_views(index, scene);
        let heads: Vec<Point3<f64>> = world.people.iter().map(|q| q.head_centre()).collect();
        let rendered: Vec<(View, ViewLabels)> = chosen
            .par_iter()
            .enumerate()
            .map(|(vi, &ci)| {
                let (camera_id, camera) = &scene.cameras[ci];
                let view_seed = sub_seed(frame_seed, 1 + vi as u64);
                let r = render_view(&world, camera, cfg.noise_sigma, view_seed);
                let eye = camera.pose.centre();
                let mut observations = Vec::new();
                for (k, head) in heads.iter().enumerate() {
                    match camera.project(head) {
                        Ok(pixel) => observations.push(HeadObservation {
                            world_index: Some(k),
                            pixel,
                            in_image: true,
                            occluded: Some(head_occluded(&world, &eye, k)),
                        }),
                        Err(Rejection::OutsideImage { pixel }) => observations.push(HeadObservation {
                            world_index: Some(k),
                            pixel,
                            in_image: false,
                            occluded: None,
                        }),
                        Err(_) => {}
                    }
                }
                let inside: Vec<Point2<f64>> =
                    observations.iter().filter(|o| o.in_image).map(|o| o.pixel).collect();
                let density = image_density(&inside, camera.width, camera.height, &cfg.density);
                let depth_prior =
                    cfg.prior.as_ref().map(|pp| depth_prior(&r.depth, &r.mask, pp, sub_seed(view_seed, 77)));
                (
                    View {
                        camera_id: camera_id.clone(),
                        camera: camera.clone(),
                        image: r.image,
                        depth_prior,
                    },
                    ViewLabels {
                        count: inside.len(),
                        heads: observations,
                        density,
                        depth: Some(r.depth),
                        instance_mask: Some(r.mask),
                    },
                )
            })
            .collect();
        let (views, view_labels): (Vec<View>, Vec<ViewLabels>) = rendered.into_iter().unzip();
        let seen_by_views = |k: usize| {
            view_labels.iter().any(|vl| vl.heads.iter().any(|o| o.world_index == Some(k) && o.in_image))
        };
        let counted: Vec<Point3<f64>> = heads
            .iter()
            .enumerate()
            .filter(|(k, h)| scene.scene_box.contains(h) && (cfg.preset != Preset::Cvcs || seen_by_views(*k)))
            .map(|(_, h)| *h)
            .collect();
        let labels = Labels {
            heads_world: heads,
            scene_count: counted.len(),
            views: view_labels,
            ground_density: ground_density(&counted, &scene.scene_box, &cfg.density),
            volume_density: volume_density(&counted, &scene.scene_box, &cfg.density),
        };
        let frame = Frame {
            id: p.id.clone(),
            scene: scene.name.clone(),
            time_index: p.time_index,
            scene_box: scene.scene_box,
            views,
        };
        LabeledFrame::new(frame, labels)
    }

    /// A human-readable provenance string. A configuration adjusted from its preset says so,
    /// with the frames and split mode it uses (the knobs `sslcounter synth` exposes) and whether
    /// any other field differs.
    pub fn source(&self) -> String {
        let c = &self.config;
        let mut text = format!(
            "sslcounter synthetic generator: preset {} size {} seed {}",
            c.preset.name(),
            c.size.name(),
            c.seed
        );
        let preset = SynthConfig::preset(c.preset, c.size, c.seed);
        if *c != preset {
            text.push_str(&format!(
                "; adjusted: frames (train, val, test) {:?}, split {:?}",
                c.frames, c.split_mode
            ));
            let rest = SynthConfig { frames: preset.frames, split_mode: preset.split_mode, ..c.clone() };
            if rest != preset {
                text.push_str(", and other fields");
            }
        }
        text
    }
}

/// Generates a whole synthetic dataset in memory (frames rendered in parallel).
pub fn generate(config: &SynthConfig) -> Result<Dataset, DataError> {
    let g = Generator::new(config)?;
    let samples = (0..g.len()).into_par_iter().map(|i| g.frame(i)).collect::<Result<Vec<_>, _>>()?;
    Ok(Dataset {
        name: config.dataset_name(),
        source: g.source(),
        density: config.density,
        depth_prior: crate::prior::DepthPriorKind::RelativeDisparity,
        samples,
        splits: g.splits(),
    })
}
