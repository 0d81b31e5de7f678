//! The bodies of the fuzz targets: what the project does with bytes from people it does not
//! trust. Shared, as this one file, by the libFuzzer targets (`fuzz/fuzz_targets/*.rs`) and
//! by the test that replays every input that ever crashed one
//! (`tests/integration/fuzz_regressions.rs`). Each returns normally on any input: an error
//! is a fine answer, a panic, an abort or a hang is a bug.

use std::path::Path;
use std::sync::OnceLock;

use prost::Message;

use clustrace_common::bvh::Bvh;
use clustrace_common::gltf_guard::LoadLimits;
use clustrace_common::trace::Traversal;
use clustrace_common::{film, gltf_load, procedural, wire};
use clustrace_proto as pb;
use clustrace_worker::RayKind;

/// Limits small enough that the fuzzer spends its time on parsing, not on big allocations
/// (what the limits themselves refuse is tested elsewhere).
const LIMITS: LoadLimits = LoadLimits {
    max_file_bytes: 1 << 20,
    max_buffer_bytes: 1 << 20,
    max_triangles: 1 << 16,
    max_texture_side: 256,
    max_texels: 1 << 18,
};

/// A glTF or GLB document from a user: loaded (URIs point into a folder that does not exist,
/// so nothing on disk is read).
pub fn gltf_load(data: &[u8]) {
    let base = Path::new("/nonexistent/clustrace-fuzz");
    let _ = gltf_load::load_bytes(&base.join("fuzz.glb"), base, data, &LIMITS);
}

/// What a coordinator receives from a worker: a `WorkerMessage`, its result payloads
/// decoded and checked against rays, as `Farm::on_result` does; also a checkpoint's film.
pub fn coordinator_messages(data: &[u8]) {
    if let Ok(pb::WorkerMessage {
        msg: Some(pb::worker_message::Msg::Result(r)),
    }) = pb::WorkerMessage::decode(data)
    {
        // The task's rays stand for the rays the coordinator sent: as many as the result.
        let n = r.hits.len() / wire::HIT_BYTES;
        let rays = rays_for(n);
        if let Ok(hits) = wire::decode_hits(&r.hits) {
            let _ = wire::check_hits(&hits, &rays, 4);
        }
        let _ = wire::decode_occlusion(&r.hits, r.hits.len());
    }
    let _ = pb::SceneRequest::decode(data);
    let _ = film::Film::decode(data);
}

/// What a worker receives from a coordinator: a `CoordinatorMessage`, a task's rays and
/// cluster sizes traced on a real BVH (hostile rays: NaN, infinities, zero directions), and
/// a scene's chunks and geometry.
pub fn worker_messages(data: &[u8]) {
    static BVH: OnceLock<Bvh> = OnceLock::new();
    let bvh = BVH.get_or_init(|| Bvh::build(&procedural::cornell_box().to_scene().positions));
    if let Ok(pb::CoordinatorMessage {
        msg: Some(pb::coordinator_message::Msg::Task(t)),
    }) = pb::CoordinatorMessage::decode(data)
        && t.rays.len() <= 1 << 16
    {
        let kind = if t.kind == 1 {
            RayKind::Occlusion
        } else {
            RayKind::Closest
        };
        let traversal = if t.traversal == 1 {
            Traversal::Stream
        } else {
            Traversal::PerRay
        };
        let _ = clustrace_worker::trace_packed(bvh, kind, traversal, &t.rays, &t.cluster_sizes);
    }
    let _ = pb::SceneChunk::decode(data);
    let _ = wire::decode_geometry(data);
}

/// `n` rays from the origin, for checking results against.
fn rays_for(n: usize) -> Vec<clustrace_common::ray::Ray> {
    let ray = clustrace_common::ray::Ray {
        origin: glam::Vec3::ZERO,
        dir: glam::Vec3::X,
        t_max: f32::INFINITY,
    };
    vec![ray; n.min(1 << 16)]
}
