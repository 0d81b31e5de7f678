//! The fuzz targets' bodies (`fuzz/src/targets.rs`, the very file the libFuzzer targets
//! compile) on every input kept under `fuzz/regressions/TARGET/` (each once crashed a
//! target, or is a hostile case worth keeping), and on hostile messages built here. A panic
//! fails the test; `fuzz/run.sh` is the search, this is the memory.

use glam::Vec3;
use prost::Message;

use clustrace_common::ray::Ray;
use clustrace_common::wire;
use clustrace_proto as pb;
use clustrace_tests::repo_root;

#[allow(dead_code)] // the three bodies, as the fuzz targets see them
#[path = "../../fuzz/src/targets.rs"]
mod targets;

type Target = fn(&[u8]);

const TARGETS: [(&str, Target); 3] = [
    ("gltf_load", targets::gltf_load),
    ("coordinator_messages", targets::coordinator_messages),
    ("worker_messages", targets::worker_messages),
];

/// The files of `fuzz/KIND/TARGET/` (none if the folder is absent).
fn kept(kind: &str, target: &str) -> Vec<Vec<u8>> {
    let dir = repo_root().join("fuzz").join(kind).join(target);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    entries
        .map(|e| std::fs::read(e.expect("entry").path()).expect("input"))
        .collect()
}

#[test]
fn every_kept_fuzz_input_runs_to_an_answer() {
    let mut replayed = 0;
    for (name, target) in TARGETS {
        for bytes in kept("regressions", name).iter().chain(&kept("seeds", name)) {
            target(bytes);
            replayed += 1;
        }
    }
    assert!(replayed >= 10, "only {replayed} inputs kept");
}

#[test]
fn the_message_seeds_are_valid_tasks_and_results() {
    // Seeds the fuzzer mutates must reach deep code: a task that traces, a result that
    // decodes (they were written by hand; the protocol may move on).
    let bvh = clustrace_common::bvh::Bvh::build(
        &clustrace_common::procedural::cornell_box()
            .to_scene()
            .positions,
    );
    let tasks = kept("seeds", "worker_messages");
    assert_eq!(tasks.len(), 4);
    for bytes in &tasks {
        let Some(pb::coordinator_message::Msg::Task(t)) =
            pb::CoordinatorMessage::decode(&bytes[..])
                .expect("decodes")
                .msg
        else {
            panic!("not a task");
        };
        let kind = if t.kind == 1 {
            clustrace_worker::RayKind::Occlusion
        } else {
            clustrace_worker::RayKind::Closest
        };
        let (_, counters) = clustrace_worker::trace_packed(
            &bvh,
            kind,
            clustrace_common::trace::Traversal::PerRay,
            &t.rays,
            &t.cluster_sizes,
        )
        .expect("the seed traces");
        assert_eq!(counters.rays, 49);
    }
    for bytes in kept("seeds", "coordinator_messages") {
        let Some(pb::worker_message::Msg::Result(r)) =
            pb::WorkerMessage::decode(&bytes[..]).expect("decodes").msg
        else {
            panic!("not a result");
        };
        assert_eq!(wire::decode_hits(&r.hits).expect("hits").len(), 8);
    }
}

fn task(rays: Vec<u8>, cluster_sizes: Vec<u32>, kind: i32, traversal: i32) -> Vec<u8> {
    pb::CoordinatorMessage {
        msg: Some(pb::coordinator_message::Msg::Task(pb::Task {
            lease: 1,
            attempt: 0,
            scene_hash: vec![0; 32],
            kind,
            traversal,
            rays,
            cluster_sizes,
        })),
    }
    .encode_to_vec()
}

#[test]
fn hostile_tasks_and_results_are_answered_not_crashed_on() {
    let nasty = [
        f32::NAN,
        f32::INFINITY,
        -f32::INFINITY,
        0.0,
        -0.0,
        f32::MAX,
        1e-45,
    ];
    let mut rays = Vec::new();
    for &a in &nasty {
        for &b in &nasty {
            rays.push(Ray {
                origin: Vec3::new(a, 0.5, b),
                dir: Vec3::new(b, a, 1.0),
                t_max: a,
            });
            rays.push(Ray {
                origin: Vec3::new(0.0, 1.0, 3.0),
                dir: Vec3::new(a, b, 0.0),
                t_max: f32::INFINITY,
            });
        }
    }
    let packed = wire::encode_rays(&rays);
    let n = rays.len() as u32;
    for kind in [0, 1, 7] {
        for traversal in [0, 1, -3] {
            for sizes in [
                vec![],
                vec![n],
                vec![1; n as usize],
                vec![u32::MAX, n.wrapping_add(1)], // sums past u32 to n
                vec![n + 1],
                vec![0, n, 0],
            ] {
                targets::worker_messages(&task(packed.clone(), sizes, kind, traversal));
            }
            targets::worker_messages(&task(
                packed[..packed.len() - 5].to_vec(),
                vec![],
                kind,
                traversal,
            ));
        }
    }
    // Results whose payload is not a whole number of hits, or whose hits point anywhere.
    for hits in [
        vec![0xff; 17],
        vec![0; 16 * 3],
        vec![0x7f; 16 * 100],
        Vec::new(),
    ] {
        let m = pb::WorkerMessage {
            msg: Some(pb::worker_message::Msg::Result(pb::TaskResult {
                lease: u64::MAX,
                hits,
                counters: None,
                trace_s: f64::NAN,
            })),
        };
        targets::coordinator_messages(&m.encode_to_vec());
    }
    // A length prefix that claims more than the message holds.
    targets::coordinator_messages(&[0x0a, 0xff, 0xff, 0xff, 0xff, 0x0f, 1, 2, 3]);
    targets::worker_messages(&[0x12, 0xff, 0xff, 0xff, 0xff, 0x0f]);
}
