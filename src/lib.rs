//! hairbake: quick image-based lighting of hair, after Neulander, "Quick Image-Based Lighting of
//! Hair" (Rhythm & Hues). See `ARCHITECTURE.md` for the map of the modules; `pipeline::Session`
//! is the one recipe from a scene to its frames.

pub use glam;

pub mod accel;
pub mod animation;
pub mod bake;
pub mod environment;
pub mod fsutil;
pub mod measure;
pub mod occlusion;
pub mod pipeline;
pub mod plan;
pub mod render;
pub mod sampling;
pub mod scene;
pub mod service;
pub mod shading;
pub mod skin;
pub mod strands;
pub mod usd;
