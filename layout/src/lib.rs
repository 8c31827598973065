//! flyscan-layout: the layout of a capture folder (DESIGN §3), defined once for every crate
//! that touches one: the server checks an upload's structure against it (it never runs the
//! pipeline), the worker downloads a capture into it, and the pipeline opens it (and
//! re-exports these names). Also the few names the pipeline and the service share beyond a
//! capture's files ([`AlignRoute`]). No dependencies beyond std by default, so that each can
//! depend on it; `serde`, `utoipa` and `clap` add those derives for the crates that want them.

mod align_route;

pub use align_route::AlignRoute;

use std::path::PathBuf;

/// The rig file (sensor models, extrinsic, time offset, exposure); optional in a static
/// capture, where absent means `{}`.
pub const RIG_FILE: &str = "rig.json";
/// The frame list (`index,file,t_start,exposure_s`).
pub const FRAMES_FILE: &str = "frames.csv";
/// The folder of the panoramas that [`FRAMES_FILE`] lists.
pub const FRAMES_DIR: &str = "frames";
/// A simulated capture's ground truth (true trajectory and rig).
pub const TRUTH_DIR: &str = "truth";
/// The scan file names a capture may carry, exactly one of them, tried in this order when
/// a capture is opened.
pub const SCAN_FILES: [&str; 6] = [
    "scan.e57", "scan.las", "scan.laz", "scan.ply", "scan.ptx", "scan.pcd",
];
/// The longest path of a file inside a capture, in bytes.
pub const MAX_PATH_BYTES: usize = 512;

/// Why a path cannot name a file inside a capture (or a job's output folder).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PathError {
    #[error("a path has 1–512 bytes")]
    Length,
    #[error("a path may not hold control characters, `\\` or `:`")]
    Characters,
    #[error("a path must be relative")]
    Absolute,
    #[error("a path must name a file")]
    NoFile,
    #[error("a path may not contain `..`")]
    Parent,
}

/// The rule for a path inside a capture: relative, `/`-separated, without `..`, control
/// characters, `\` or `:`; empty and `.` segments are dropped. Answers the normalised path,
/// the one stored and the one files are written under.
pub fn check_path(path: &str) -> Result<String, PathError> {
    if path.is_empty() || path.len() > MAX_PATH_BYTES {
        return Err(PathError::Length);
    }
    if path
        .chars()
        .any(|c| c.is_control() || c == '\\' || c == ':')
    {
        return Err(PathError::Characters);
    }
    if path.starts_with('/') {
        return Err(PathError::Absolute);
    }
    let segments: Vec<&str> = path
        .split('/')
        .filter(|s| !s.is_empty() && *s != ".")
        .collect();
    if segments.is_empty() {
        return Err(PathError::NoFile);
    }
    if segments.contains(&"..") {
        return Err(PathError::Parent);
    }
    Ok(segments.join("/"))
}

/// [`check_path`] as a relative path to join to a folder (the file never lands outside it).
pub fn relative_path(path: &str) -> Result<PathBuf, PathError> {
    Ok(check_path(path)?.split('/').collect())
}

/// Whether a normalised path is a panorama under [`FRAMES_DIR`].
pub fn is_frame(path: &str) -> bool {
    path.strip_prefix(FRAMES_DIR)
        .is_some_and(|rest| rest.starts_with('/'))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_normalised_or_refused() {
        assert_eq!(
            check_path("frames//000001.jpg").unwrap(),
            "frames/000001.jpg"
        );
        assert_eq!(check_path("./rig.json").unwrap(), "rig.json");
        for (bad, why) in [
            ("", PathError::Length),
            ("/etc/passwd", PathError::Absolute),
            ("../x", PathError::Parent),
            ("a/../../x", PathError::Parent),
            ("a\\b", PathError::Characters),
            ("c:x", PathError::Characters),
            ("a\u{0}b", PathError::Characters),
            ("./", PathError::NoFile),
        ] {
            assert_eq!(check_path(bad), Err(why), "{bad:?}");
        }
        assert!(check_path(&"a".repeat(MAX_PATH_BYTES + 1)).is_err());
    }

    #[test]
    fn relative_paths_stay_inside_their_folder() {
        let p = relative_path("frames/000001.jpg").unwrap();
        assert_eq!(p, PathBuf::from("frames").join("000001.jpg"));
        assert!(p.is_relative());
        assert!(relative_path("/etc/passwd").is_err());
    }

    #[test]
    fn frames_are_under_their_folder() {
        assert!(is_frame("frames/000000.jpg"));
        assert!(!is_frame("frames.csv"));
        assert!(!is_frame("framesx/1.jpg"));
    }
}
