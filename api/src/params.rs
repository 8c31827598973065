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
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub baselines: bool,
    /// The path, among the capture's files, of a TUM trajectory of the camera
    /// (`t_world_camera`, as `flyscan rectify --trajectory` reads it), e.g. from an INS: the
    /// capture is rectified with it and its motion is not estimated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<String>,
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

/// Global registration route of an alignment: one definition, shared with the pipeline's
/// settings and the command line.
pub use flyscan_layout::AlignRoute;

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
    /// The path, among each aerial capture's files, of its own TUM trajectory of the camera
    /// (the `trajectory` of its `rectify` child): every aerial capture is rectified with its
    /// file at this path, none has its motion estimated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<String>,
}

/// `validate`: the content check of one capture, queued by the server when the capture's
/// structure passed. Extra fields are ignored, as they always were.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ValidateParams {
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub captures: Vec<Uuid>,
    /// The older spelling of a one-capture list, still read.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture_id: Option<Uuid>,
}

/// The typed params of every job kind of DESIGN §6, tagged by the kind's name: exactly the
/// (`kind`, `params`) pair a job is created and stored with. A request is parsed into it once
/// where it enters (the server's `POST /v1/jobs`, a survey's children), and the worker runs a
/// job from it, so no crate matches kinds by their names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", content = "params", rename_all = "snake_case")]
pub enum JobParams {
    Rectify(RectifyParams),
    Calibrate(CalibrateParams),
    Align(AlignParams),
    Evaluate(EvaluateParams),
    Survey(SurveyParams),
    Validate(ValidateParams),
}

/// Why a job's params could not be read back from storage (a job of a DESIGN §6 kind whose
/// stored params do not fit it).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{kind} params do not fit: {message}")]
pub struct ParamsError {
    /// The job's kind.
    pub kind: String,
    /// What does not fit.
    pub message: String,
}

impl JobParams {
    /// The names of the kinds, as the queue and the wire spell them.
    pub const KINDS: [&'static str; 6] = [
        "rectify",
        "calibrate",
        "align",
        "evaluate",
        "survey",
        "validate",
    ];

    /// Whether `kind` names one of these kinds (others are a deployment's or a test's own).
    pub fn is_kind(kind: &str) -> bool {
        Self::KINDS.contains(&kind)
    }

    /// The kind's name.
    pub fn kind(&self) -> &'static str {
        match self {
            JobParams::Rectify(_) => "rectify",
            JobParams::Calibrate(_) => "calibrate",
            JobParams::Align(_) => "align",
            JobParams::Evaluate(_) => "evaluate",
            JobParams::Survey(_) => "survey",
            JobParams::Validate(_) => "validate",
        }
    }

    /// The captures the job reads.
    pub fn captures(&self) -> &[Uuid] {
        match self {
            JobParams::Rectify(p) => &p.captures,
            JobParams::Calibrate(p) => &p.captures,
            JobParams::Align(p) => &p.captures,
            JobParams::Evaluate(p) => &p.captures,
            JobParams::Survey(p) => &p.captures,
            JobParams::Validate(p) => &p.captures,
        }
    }

    fn captures_mut(&mut self) -> &mut Vec<Uuid> {
        match self {
            JobParams::Rectify(p) => &mut p.captures,
            JobParams::Calibrate(p) => &mut p.captures,
            JobParams::Align(p) => &mut p.captures,
            JobParams::Evaluate(p) => &mut p.captures,
            JobParams::Survey(p) => &mut p.captures,
            JobParams::Validate(p) => &mut p.captures,
        }
    }

    /// Replaces the captures the job reads.
    pub fn set_captures(&mut self, captures: Vec<Uuid>) {
        *self.captures_mut() = captures;
    }

    /// Reads the params of `POST /v1/jobs` (`captures` is the request's list; a `captures`
    /// inside `params` is ignored) and checks their shape. `None`: `kind` is not one of
    /// [`Self::KINDS`]. Checks needing the database (that the captures and jobs exist) are
    /// the server's.
    pub fn from_request(
        kind: &str,
        captures: &[Uuid],
        params: &serde_json::Map<String, serde_json::Value>,
    ) -> Option<Result<JobParams, Vec<ItemProblem>>> {
        if !Self::is_kind(kind) {
            return None;
        }
        let mut shape = params.clone();
        shape.remove(CAPTURES);
        let tagged = serde_json::json!({ "kind": kind, "params": shape });
        Some(match serde_json::from_value::<JobParams>(tagged) {
            Err(e) => Err(vec![ItemProblem {
                path: "params".into(),
                message: e.to_string(),
            }]),
            Ok(mut typed) => {
                typed.set_captures(captures.to_vec());
                let problems = typed.check();
                if problems.is_empty() {
                    Ok(typed)
                } else {
                    Err(problems)
                }
            }
        })
    }

    /// Reads a stored job's params (`captures` included). `None`: `kind` is not one of
    /// [`Self::KINDS`].
    pub fn from_stored(
        kind: &str,
        params: &serde_json::Value,
    ) -> Option<Result<JobParams, ParamsError>> {
        if !Self::is_kind(kind) {
            return None;
        }
        let tagged = serde_json::json!({ "kind": kind, "params": params });
        Some(
            serde_json::from_value::<JobParams>(tagged).map_err(|e| ParamsError {
                kind: kind.to_owned(),
                message: e.to_string(),
            }),
        )
    }

    /// The params object to store (`captures` included).
    pub fn to_stored(&self) -> serde_json::Value {
        let tagged = serde_json::to_value(self).unwrap_or_default();
        tagged
            .get("params")
            .cloned()
            .unwrap_or_else(|| serde_json::Value::Object(serde_json::Map::new()))
    }

    /// The shape problems of these params: how many captures the kind takes, lengths that
    /// must be positive, settings that must be objects.
    pub fn check(&self) -> Vec<ItemProblem> {
        let mut problems = Vec::new();
        let mut problem = |path: &str, message: String| {
            problems.push(ItemProblem {
                path: path.to_owned(),
                message,
            })
        };
        let object = |config: &Option<serde_json::Value>| {
            config.as_ref().is_none_or(serde_json::Value::is_object)
        };
        let check_align =
            |s: &AlignSettings, prefix: &str, problem: &mut dyn FnMut(&str, String)| {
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
        let captures = self.captures();
        match self {
            JobParams::Rectify(p) => {
                if captures.len() != 1 {
                    problem(
                        "captures",
                        format!("takes one capture, got {}", captures.len()),
                    );
                }
                if !object(&p.config) {
                    problem("params.config", "must be an object".into());
                }
                check_trajectory(&p.trajectory, "params.trajectory", &mut problem);
            }
            JobParams::Calibrate(p) => {
                if captures.len() != 1 {
                    problem(
                        "captures",
                        format!("takes one static capture, got {}", captures.len()),
                    );
                }
                if !object(&p.config) {
                    problem("params.config", "must be an object".into());
                }
            }
            JobParams::Align(p) => {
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
            }
            JobParams::Evaluate(_) => {
                if captures.len() > 1 {
                    problem(
                        "captures",
                        format!(
                            "takes at most one capture (the one with the truth), got {}",
                            captures.len()
                        ),
                    );
                }
            }
            JobParams::Survey(p) => {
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
                check_trajectory(&p.trajectory, "params.trajectory", &mut problem);
            }
            JobParams::Validate(_) => {
                if captures.len() != 1 {
                    problem(
                        "captures",
                        format!("takes one capture, got {}", captures.len()),
                    );
                }
            }
        }
        problems
    }
}

/// A given trajectory names a file inside a capture: a safe relative path.
fn check_trajectory(path: &Option<String>, key: &str, problem: &mut dyn FnMut(&str, String)) {
    if let Some(path) = path
        && let Err(why) = flyscan_layout::check_path(path)
    {
        problem(
            key,
            format!("must name a file among the capture's files: {why}"),
        );
    }
}

/// The key of a job's params that holds the captures it reads.
pub const CAPTURES: &str = "captures";

/// What a stored job reads: the captures and the other jobs (their results) it names. The
/// store keeps these as rows beside the job, so "is this capture or job still in use" is a
/// lookup by id, not a search of the params' text.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct JobInputs {
    pub captures: Vec<Uuid>,
    pub jobs: Vec<Uuid>,
}

impl JobInputs {
    /// The inputs of a stored job: its kind's typed references (every capture, an
    /// `evaluate`'s reference capture, an `align`'s and an `evaluate`'s jobs); for a kind of
    /// a deployment's or test's own, or params that do not fit their kind, the UUIDs of the
    /// params' `captures` list (the server stores every request's captures there).
    pub fn of_stored(kind: &str, params: &serde_json::Value) -> JobInputs {
        let mut inputs = match JobParams::from_stored(kind, params) {
            Some(Ok(typed)) => typed.inputs(),
            _ => JobInputs {
                captures: params
                    .get(CAPTURES)
                    .and_then(serde_json::Value::as_array)
                    .map(|items| {
                        items
                            .iter()
                            .filter_map(|v| v.as_str().and_then(|s| s.parse().ok()))
                            .collect()
                    })
                    .unwrap_or_default(),
                jobs: Vec::new(),
            },
        };
        for list in [&mut inputs.captures, &mut inputs.jobs] {
            list.sort();
            list.dedup();
        }
        inputs
    }
}

impl JobParams {
    /// The captures and jobs these params name.
    pub fn inputs(&self) -> JobInputs {
        let mut captures = self.captures().to_vec();
        let mut jobs = Vec::new();
        match self {
            JobParams::Align(p) => jobs.extend(&p.jobs),
            JobParams::Evaluate(p) => {
                jobs.push(p.job);
                captures.extend(p.reference);
            }
            JobParams::Validate(p) => captures.extend(p.capture_id),
            JobParams::Rectify(_) | JobParams::Calibrate(_) | JobParams::Survey(_) => {}
        }
        JobInputs { captures, jobs }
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

    fn check(
        kind: &str,
        captures: &[Uuid],
        params: serde_json::Value,
    ) -> Option<Result<JobParams, Vec<ItemProblem>>> {
        JobParams::from_request(kind, captures, params.as_object().unwrap())
    }

    #[test]
    fn each_kind_checks_its_captures_and_fields() {
        let ok =
            |kind, captures: &[Uuid], params| matches!(check(kind, captures, params), Some(Ok(_)));
        let err = |kind, captures: &[Uuid], params| -> Vec<ItemProblem> {
            match check(kind, captures, params) {
                Some(Err(e)) => e,
                other => panic!("{kind}: expected problems, got {other:?}"),
            }
        };
        assert!(ok("rectify", &ids(1), json!({})));
        err("rectify", &ids(2), json!({}));
        let e = err("rectify", &ids(1), json!({"confg": {}}));
        assert!(e[0].message.contains("confg"), "{e:?}");
        assert!(ok("calibrate", &ids(1), json!({"refine": true})));
        err("align", &ids(1), json!({}));
        let job = Uuid::from_u128(99);
        assert!(ok("align", &ids(1), json!({"jobs": [job]})));
        let e = err("align", &ids(2), json!({"voxel": -1.0}));
        assert_eq!(e[0].path, "params.voxel");
        err("align", &ids(2), json!({"route": "sideways"}));
        assert!(ok("evaluate", &[], json!({"job": job})));
        err("evaluate", &[], json!({}));
        err("evaluate", &ids(2), json!({"job": job}));
        assert!(ok("survey", &ids(2), json!({"align": {"voxel": 0.1}})));
        err("survey", &ids(1), json!({}));
        let twice = [Uuid::from_u128(1), Uuid::from_u128(1)];
        err("survey", &twice, json!({}));
        // A given trajectory names a file inside the capture.
        assert!(ok(
            "rectify",
            &ids(1),
            json!({"trajectory": "ins/poses.tum"})
        ));
        assert!(ok(
            "survey",
            &ids(2),
            json!({"trajectory": "trajectory.tum"})
        ));
        for bad in ["../poses.tum", "/tmp/poses.tum", ""] {
            let e = err("rectify", &ids(1), json!({"trajectory": bad}));
            assert_eq!(e[0].path, "params.trajectory", "{bad:?}: {e:?}");
            let e = err("survey", &ids(2), json!({"trajectory": bad}));
            assert_eq!(e[0].path, "params.trajectory", "{bad:?}: {e:?}");
        }
        assert!(ok("validate", &ids(1), json!({"anything": 1})));
        err("validate", &[], json!({}));
        assert!(check("noop", &[], json!({"anything": 1})).is_none());
    }

    #[test]
    fn the_request_captures_replace_those_in_params() {
        let Some(Ok(p)) = check("rectify", &ids(1), json!({"captures": ids(3)})) else {
            panic!("rectify params")
        };
        assert_eq!(p.captures(), ids(1).as_slice());
        assert_eq!(p.kind(), "rectify");
    }

    #[test]
    fn every_kind_round_trips_through_storage() {
        for kind in JobParams::KINDS {
            let stored = json!({"captures": ids(2), "job": Uuid::from_u128(9)});
            let stored = if kind == "evaluate" {
                stored
            } else {
                json!({"captures": ids(2)})
            };
            let p = JobParams::from_stored(kind, &stored).unwrap().unwrap();
            assert_eq!(p.kind(), kind);
            let again = JobParams::from_stored(kind, &p.to_stored())
                .unwrap()
                .unwrap();
            assert_eq!(again, p, "{kind}");
            assert_eq!(again.captures(), ids(2).as_slice());
        }
        assert!(JobParams::from_stored("teleport", &json!({})).is_none());
        let e = JobParams::from_stored("rectify", &json!({"confg": 1}))
            .unwrap()
            .unwrap_err();
        assert!(e.to_string().contains("confg"), "{e}");
    }

    #[test]
    fn inputs_name_every_capture_and_job_a_stored_job_reads() {
        let job = Uuid::from_u128(9);
        let reference = Uuid::from_u128(7);
        let e = JobInputs::of_stored(
            "evaluate",
            &json!({"captures": ids(1), "job": job, "reference": reference}),
        );
        assert_eq!(e.captures, vec![Uuid::from_u128(1), reference]);
        assert_eq!(e.jobs, vec![job]);
        let a = JobInputs::of_stored("align", &json!({"captures": ids(2), "jobs": [job, job]}));
        assert_eq!((a.captures, a.jobs), (ids(2), vec![job]));
        let v = JobInputs::of_stored("validate", &json!({"capture_id": reference}));
        assert_eq!(v.captures, vec![reference]);
        // A kind of its own: the UUIDs of its captures list, nothing else it mentions.
        let own = JobInputs::of_stored(
            "noop",
            &json!({"captures": [Uuid::from_u128(3), "not-an-id", 4], "note": job}),
        );
        assert_eq!(
            own,
            JobInputs {
                captures: vec![Uuid::from_u128(3)],
                jobs: vec![]
            }
        );
        // A mention in free text is not a use.
        let r = JobInputs::of_stored(
            "rectify",
            &json!({"captures": ids(1), "config": {"motion": {"note": job.to_string()}}}),
        );
        assert!(r.jobs.is_empty());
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
