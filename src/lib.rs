//! hairbake: quick image-based lighting of hair, after Neulander, "Quick Image-Based Lighting of
//! Hair" (Rhythm & Hues). See `ARCHITECTURE.md` for the map of the modules.

pub use glam;

pub mod accel;
pub mod accuracy;
pub mod animation;
pub mod bake;
pub mod bench;
pub mod environment;
pub mod fsutil;
pub mod occlusion;
pub mod pipeline;
pub mod plan;
pub mod plot;
pub mod reference;
pub mod render;
pub mod rng;
pub mod scene;
pub mod service;
pub mod shading;
pub mod skin;
pub mod strands;
