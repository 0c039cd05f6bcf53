//! The synthetic multi-view crowd generator.
//!
//! A scene is a textured ground plane with static occluders (boxes, poles, trees) and people
//! (a capsule body 1.5-1.9 m tall with varied widths and clothing colours, and a head sphere;
//! the annotation is the head centre). People walk in groups between waypoints and linger at
//! hotspots, forming congested clusters ([`crowd`]); consecutive frames are consecutive
//! simulation states.
//!
//! Every split is made of several clips (separately simulated sequences). Each clip's crowd size
//! is drawn over the preset's range ([`SynthConfig::people`], stratified over a split's clips so
//! that even a split of a few clips spans it), drifts within the clip, and is reached by groups
//! arriving from and leaving through the edge of the walking area, so scene counts vary over a
//! split as they do over the real benchmarks ([`Generator::count_stats`] measures them without
//! rendering; the written manifest records them). Calibrated cameras stand around and above the area looking down, with
//! optional lens distortion. The ray caster ([`raycast`]) renders RGB, metric depth along the
//! ray and an instance mask per view; the labels are exact ([`crate::sample::Labels`]), and a
//! Depth Anything-like prior ([`prior`]) is derived from the true depth.
//!
//! Three presets mirror the statistics of the real benchmarks at reduced resolution (see
//! [`Preset`]), each at three [`Size`]s. Everything is deterministic in the seed: frames are
//! rendered in parallel, but every random stream is derived from `(seed, purpose, index)`.
//!
//! ## Which count each metric uses
//! - **View count** (camera-view metrics, C1/C2/C3 columns): the number of heads whose centre
//!   projects inside that view's image (occluded or not, inside the scene box or not); the image
//!   density map sums to it.
//! - **Scene count** (scene-level MAE/NAE): the number of heads inside the scene box; for the
//!   `cvcs` preset, only those that are also inside at least one of the frame's sampled views
//!   (the CVCS convention). The ground-plane map and the 3D volume sum to it.

mod config;
pub mod crowd;
mod generator;
pub mod prior;
pub mod raycast;
mod scene;
#[cfg(test)]
mod tests;
pub mod world;

pub use config::*;
pub use generator::*;
pub use scene::*;
