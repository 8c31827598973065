//! Cloud-to-cloud distance to a reference ground scan (DESIGN §4 step 8, the paper's §4.1 and
//! Fig. 8), for `flyscan eval --reference`: the method's rectified cloud is registered to the
//! static capture with [`super::register_pair`] (no guess), each baseline's cloud by ICP from
//! the method's transform (they share W), and then every point's closest-point distance to
//! the reference is summarised.

use super::c2c::c2c_distances;
use super::inputs::{LoadOptions, load_input};
use super::knn::PointIndex;
use super::{AlignCloud, AlignConfig, prepare_target, register_pair};
use crate::error::{Error, Result};
use crate::evaluate::ErrorStats;
use crate::rectify::{RectifyConfig, rectify};
use crate::scan::Scan;
use crate::trajectory::Trajectory;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Median and 95th percentile of closest-point distances, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct C2cSummary {
    pub median: f64,
    pub p95: f64,
}

/// C2C of the method (the output folder's cloud and landmarks, registered without a guess)
/// and of each named trajectory's rectification of `raw` (ICP from the method's transform),
/// keyed by name; the method's own entry is `"method"`.
pub fn c2c_to_reference(
    reference_dir: &Path,
    out_dir: &Path,
    raw: &Scan,
    extrinsic_camera_scanner: &Isometry3<f64>,
    trajectories: &[(String, Trajectory)],
    config: &AlignConfig,
) -> Result<BTreeMap<String, C2cSummary>> {
    let options = LoadOptions::default();
    let reference = load_input(reference_dir, &options)?;
    let method = load_input(out_dir, &options)?;
    let mut target = prepare_target(&reference.cloud, config);
    let registration = register_pair(
        &method.cloud,
        &mut target,
        &reference.cloud.points,
        None,
        config,
    )
    .ok_or_else(|| {
        Error::Stage(format!(
            "eval: the rectified cloud could not be registered to the reference {}",
            reference_dir.display()
        ))
    })?;
    tracing::info!(route = ?registration.route, score = registration.score, "registered to the reference");
    let t_ref_world = registration.t_target_source;
    let index = PointIndex::new(&reference.cloud.points);
    let summary = |points: &[[f64; 3]], t: &Isometry3<f64>| {
        let moved = super::icp::transform_points(points, t);
        let s = ErrorStats::of(c2c_distances(&moved, &index));
        C2cSummary {
            median: s.median,
            p95: s.p95,
        }
    };
    let mut out = BTreeMap::new();
    out.insert(
        "method".to_string(),
        summary(&method.cloud.points, &t_ref_world),
    );
    for (name, trajectory) in trajectories {
        let (cloud, _) = rectify(
            raw,
            trajectory,
            extrinsic_camera_scanner,
            &RectifyConfig::default(),
        )?;
        let cloud = AlignCloud {
            name: name.clone(),
            points: cloud.points,
            landmarks: None,
            viewpoint: [0.0; 3],
        };
        let t = register_pair(
            &cloud,
            &mut target,
            &reference.cloud.points,
            Some(&t_ref_world),
            config,
        )
        .map_or(t_ref_world, |r| r.t_target_source);
        out.insert(name.clone(), summary(&cloud.points, &t));
    }
    Ok(out)
}
