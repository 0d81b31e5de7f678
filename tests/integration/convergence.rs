//! Time against error: an unbiased renderer's RMSE falls as 1/√spp.

use std::sync::Arc;

use clustrace_coordinator::bench::convergence::{Runner, measure, render_reference, spp_ladder};
use clustrace_coordinator::render::{Mode, Prepared, RenderSettings};

/// The bundled Cornell box at 1 to 64 spp against a 4096-spp reference of its own seed: the
/// fitted log-log slope of RMSE against spp is −0.5 ± 0.1.
#[test]
fn rmse_of_the_bundled_scene_falls_as_one_over_the_square_root_of_spp() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cornell-box.gltf");
    let loaded = clustrace_common::gltf_load::load(&path).expect("bundled scene");
    let prepared = Arc::new(Prepared::new(loaded.scene));
    let base = RenderSettings {
        width: 24,
        height: 24,
        max_depth: 5,
        ..RenderSettings::default()
    };
    let reference = render_reference(&prepared, &base, 4096, 2).expect("reference");
    let curve = measure(
        &prepared,
        &base,
        Runner::InProcess(Mode::Clustered),
        &spp_ladder(64),
        &reference,
        2,
    )
    .expect("renders");
    let rmse: Vec<f64> = curve.points.iter().map(|p| p.error.rmse).collect();
    assert_eq!(curve.points.len(), 7);
    assert!(
        (curve.rmse_slope + 0.5).abs() <= 0.1,
        "slope {:.3}, RMSE by spp {rmse:?}",
        curve.rmse_slope
    );
    assert!(
        rmse[6] < rmse[0] / 4.0,
        "64 spp must be clearly better than 1: {rmse:?}"
    );
}
