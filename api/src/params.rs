//! The typed parameters of each job kind: what `params` of `POST /v1/jobs` may hold, as the
//! server checks it (a 422 `invalid_params` problem otherwise) and as the worker reads it back
//! from the stored job. The stored params carry the request's `captures` too. Pipeline
//! settings (`config`) stay opaque JSON objects here: the server never runs the pipeline, so
//! the worker checks them (and fails the job `invalid_params` if they do not fit).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use crate::ItemProblem;

/// `rectify`: one aerial capture (with the extrinsic in its rig.json).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RectifyParams {
    /// Filled by the server from the request's `captures`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub captures: Vec<Uuid>,
    /// Pipeline settings (a `flyscan rectify --config` object); missing keys take defaults.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub config: Option<serde_json::Value>,
    /// Also save the fitted baselines' trajectories (for a later `evaluate`).
    #[serde(default)]
    pub baselines: bool,
}

/// `calibrate`: one static capture; the result is a rig.json with the estimated extrinsic.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrateParams {
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub captures: Vec<Uuid>,
    /// Calibration settings (a `flyscan calibrate --config` object).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub config: Option<serde_json::Value>,
    /// Refine the extrinsic already in the capture's rig.json instead of searching from
    /// scratch (`flyscan calibrate --init`).
    #[serde(default)]
    pub refine: bool,
}

/// Global registration route of an alignment (`flyscan align --route`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlignRoute {
    /// Landmarks first, the geometric route as the fallback.
    #[default]
    Auto,
    Landmarks,
    Geometric,
}

impl AlignRoute {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            AlignRoute::Auto => "auto",
            AlignRoute::Landmarks => "landmarks",
            AlignRoute::Geometric => "geometric",
        }
    }
}

/// How an alignment runs (shared by `align` and the last step of `survey`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AlignSettings {
    /// Thin the merged cloud to one point per voxel of this edge, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voxel: Option<f64>,
    #[serde(default)]
    pub route: AlignRoute,
    /// Alignment settings (a `flyscan align --config` object).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub config: Option<serde_json::Value>,
}

/// `align`: static captures (`captures`) and succeeded rectify jobs (`jobs`) brought into the
/// frame of the first input: the first capture, or the first job when there is no capture.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AlignParams {
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub captures: Vec<Uuid>,
    /// Rectify jobs whose results are aligned (after the captures).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub jobs: Vec<Uuid>,
    /// Thin the merged cloud to one point per voxel of this edge, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voxel: Option<f64>,
    #[serde(default)]
    pub route: AlignRoute,
    /// Alignment settings (a `flyscan align --config` object).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub config: Option<serde_json::Value>,
}

impl AlignParams {
    /// The settings part, as a survey holds it.
    pub fn settings(&self) -> AlignSettings {
        AlignSettings {
            voxel: self.voxel,
            route: self.route,
            config: self.config.clone(),
        }
    }
}

/// `evaluate`: scores a succeeded rectify job against the truth in its capture (a simulated
/// capture uploaded with its `truth/` folder), a static reference capture of the same site
/// (each cloud's distance to the reference's local surface), or both.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EvaluateParams {
    /// At most one: the rectified capture (with its truth, if any); the rectify job's own
    /// capture by default.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub captures: Vec<Uuid>,
    /// The rectify job to score.
    pub job: Uuid,
    /// A static capture of the same site to compare with (required without a truth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<Uuid>,
    /// Evaluate at most this many evenly spaced points (0 = all).
    #[serde(default)]
    pub max_points: usize,
}

/// `survey`: one child `rectify` job per capture, then one alignment of all their results
/// (in the order of `captures`: the first is the frame).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SurveyParams {
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub captures: Vec<Uuid>,
    /// Pipeline settings for every rectification.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub config: Option<serde_json::Value>,
    #[serde(default)]
    pub align: AlignSettings,
}

/// Checks the shape of a job's params for the kinds of DESIGN §6 (`captures` is the
/// request's list). Kinds not listed here (a deployment's own) are accepted as they are.
/// Checks needing the database (that the captures and jobs exist) are the server's.
pub fn check_job_params(
    kind: &str,
    captures: &[Uuid],
    params: &serde_json::Value,
) -> Result<(), Vec<ItemProblem>> {
    let mut problems = Vec::new();
    let mut problem = |path: &str, message: String| {
        problems.push(ItemProblem {
            path: path.to_owned(),
            message,
        })
    };
    fn parse<T: serde::de::DeserializeOwned>(params: &serde_json::Value) -> Result<T, ItemProblem> {
        serde_json::from_value(params.clone()).map_err(|e| ItemProblem {
            path: "params".into(),
            message: e.to_string(),
        })
    }
    let object = |config: &Option<serde_json::Value>| {
        config.as_ref().is_none_or(serde_json::Value::is_object)
    };
    let check_align = |s: &AlignSettings, prefix: &str, problem: &mut dyn FnMut(&str, String)| {
        if let Some(v) = s.voxel
            && !(v.is_finite() && v > 0.0)
        {
            problem(
                &format!("{prefix}voxel"),
                format!("must be a positive length in metres, got {v}"),
            );
        }
        if !object(&s.config) {
            problem(&format!("{prefix}config"), "must be an object".into());
        }
    };
    let distinct = |ids: &[Uuid]| {
        let mut seen = std::collections::BTreeSet::new();
        ids.iter().all(|id| seen.insert(*id))
    };
    let result = match kind {
        "rectify" => parse::<RectifyParams>(params).map(|p| {
            if captures.len() != 1 {
                problem(
                    "captures",
                    format!("takes one capture, got {}", captures.len()),
                );
            }
            if !object(&p.config) {
                problem("params.config", "must be an object".into());
            }
        }),
        "calibrate" => parse::<CalibrateParams>(params).map(|p| {
            if captures.len() != 1 {
                problem(
                    "captures",
                    format!("takes one static capture, got {}", captures.len()),
                );
            }
            if !object(&p.config) {
                problem("params.config", "must be an object".into());
            }
        }),
        "align" => parse::<AlignParams>(params).map(|p| {
            let n = captures.len() + p.jobs.len();
            if n < 2 {
                problem(
                    "captures",
                    format!("align needs at least two inputs (captures and jobs), got {n}"),
                );
            }
            if !distinct(captures) || !distinct(&p.jobs) {
                problem("captures", "an input is listed twice".into());
            }
            check_align(&p.settings(), "params.", &mut problem);
        }),
        "evaluate" => parse::<EvaluateParams>(params).map(|_| {
            if captures.len() > 1 {
                problem(
                    "captures",
                    format!(
                        "takes at most one capture (the one with the truth), got {}",
                        captures.len()
                    ),
                );
            }
        }),
        "survey" => parse::<SurveyParams>(params).map(|p| {
            if captures.len() < 2 {
                problem(
                    "captures",
                    format!(
                        "a survey aligns its captures: it needs at least two, got {}",
                        captures.len()
                    ),
                );
            }
            if !distinct(captures) {
                problem("captures", "a capture is listed twice".into());
            }
            if !object(&p.config) {
                problem("params.config", "must be an object".into());
            }
            check_align(&p.align, "params.align.", &mut problem);
        }),
        "validate" => {
            if captures.len() != 1 {
                problem(
                    "captures",
                    format!("takes one capture, got {}", captures.len()),
                );
            }
            Ok(())
        }
        _ => Ok(()),
    };
    if let Err(p) = result {
        problems.push(p);
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(problems)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    fn ids(n: u128) -> Vec<Uuid> {
        (1..=n).map(Uuid::from_u128).collect()
    }

    #[test]
    fn each_kind_checks_its_captures_and_fields() {
        assert!(check_job_params("rectify", &ids(1), &json!({})).is_ok());
        assert!(check_job_params("rectify", &ids(2), &json!({})).is_err());
        let e = check_job_params("rectify", &ids(1), &json!({"confg": {}})).unwrap_err();
        assert!(e[0].message.contains("confg"), "{e:?}");
        assert!(check_job_params("calibrate", &ids(1), &json!({"refine": true})).is_ok());
        assert!(check_job_params("align", &ids(1), &json!({})).is_err());
        let job = Uuid::from_u128(99);
        assert!(check_job_params("align", &ids(1), &json!({"jobs": [job]})).is_ok());
        let e = check_job_params("align", &ids(2), &json!({"voxel": -1.0})).unwrap_err();
        assert_eq!(e[0].path, "params.voxel");
        assert!(check_job_params("align", &ids(2), &json!({"route": "sideways"})).is_err());
        assert!(check_job_params("evaluate", &[], &json!({"job": job})).is_ok());
        assert!(check_job_params("evaluate", &[], &json!({})).is_err());
        assert!(check_job_params("evaluate", &ids(2), &json!({"job": job})).is_err());
        assert!(check_job_params("survey", &ids(2), &json!({"align": {"voxel": 0.1}})).is_ok());
        assert!(check_job_params("survey", &ids(1), &json!({})).is_err());
        let twice = [Uuid::from_u128(1), Uuid::from_u128(1)];
        assert!(check_job_params("survey", &twice, &json!({})).is_err());
        assert!(check_job_params("noop", &[], &json!({"anything": 1})).is_ok());
    }

    #[test]
    fn stored_params_read_back_with_their_captures() {
        let stored = json!({"captures": ids(2), "align": {"route": "geometric"}});
        let p: SurveyParams = serde_json::from_value(stored).unwrap();
        assert_eq!(p.captures.len(), 2);
        assert_eq!(p.align.route, AlignRoute::Geometric);
        let a: AlignParams =
            serde_json::from_value(json!({"captures": ids(1), "voxel": 0.05, "jobs": []})).unwrap();
        assert_eq!(a.settings().voxel, Some(0.05));
    }
}
