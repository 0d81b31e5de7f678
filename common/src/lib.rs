//! The renderer's core, free of any async runtime or network code: scenes loaded from glTF,
//! the camera, materials and their BSDF, lights, the BVH with its one intersection routine,
//! counter-based random numbers, sampling routines and the film with its image output.
//!
//! Every backend (in-process threads, worker processes) traces with [`bvh::Bvh`], so a hit is
//! the same bits wherever it was computed.

pub mod bsdf;
pub mod bvh;
pub mod camera;
pub mod error;
pub mod features;
pub mod film;
pub mod gltf_guard;
pub mod gltf_load;
pub mod intersect;
pub mod light;
pub mod material;
pub mod procedural;
pub mod ray;
pub mod rng;
pub mod sampling;
pub mod scene;
pub mod texture;
pub mod trace;
pub mod wire;

pub use error::{Error, Result};
