//! COPC (cloud-optimised point cloud): a LAZ 1.4 file whose chunks are the nodes of an octree
//! of thinned levels, indexed by the COPC info VLR and the hierarchy EVLR, so that QGIS, PDAL
//! and Potree open a rectified or merged cloud level by level. Written through the
//! `copc-writer` crate from the scan's own columns (no copy of the cloud, no `las` types
//! shared with it); read back by [`super::las`], since a COPC file is a LAZ file.
//!
//! Points are encoded as the LAS writer encodes them ([`super::las::StoredAttributes`]):
//! point format 7 with colour, 6 without; adjusted standard GPS time; intensity as
//! `round(i * 65535)`; colour as `c * 257`; a 0.1 mm scale with the offset at the middle of
//! the data. The file is written to a temporary sibling and renamed into place, so a failure
//! or a stop leaves no file under the final name.

use crate::error::{Error, Result};
use crate::formats::las::{StoredAttributes, axis_transform};
use crate::progress::Flow;
use crate::scan::Scan;
use copc_core::{Bounds, CancelCheck};
use copc_writer::{CopcPointFields, CopcPointSource, CopcWriteMetadata, CopcWriterParams};
use std::path::Path;

/// How a COPC file's name ends (`rectified.copc.laz`): what viewers look for.
pub const COPC_SUFFIX: &str = ".copc.laz";

/// The COPC file name of a cloud named `stem`.
pub fn copc_file_name(stem: &str) -> String {
    format!("{stem}{COPC_SUFFIX}")
}

/// Writes `scan` (positions, time, intensity and colour where it has them) as a COPC file at
/// `path`. `flow` is asked every few thousand points whether to go on; a stop returns
/// [`Error::Cancelled`]. An empty scan is refused: COPC has no empty octree.
pub fn write(path: &Path, scan: &Scan, flow: &dyn Fn() -> Flow) -> Result<()> {
    scan.check_consistent()
        .map_err(|m| Error::invalid(path, format!("cannot write this scan: {m}")))?;
    let Some(bounds) = bounds(scan) else {
        return Err(Error::invalid(
            path,
            "cannot write an empty cloud as COPC (it has no octree)",
        ));
    };
    if scan.pose != nalgebra::Isometry3::identity() {
        tracing::warn!(file = %path.display(), "COPC has no scan pose: the pose is not written");
    }
    let transform = |axis| axis_transform(scan, axis).map_err(|m| Error::invalid(path, m));
    let (tx, ty, tz) = (transform(0)?, transform(1)?, transform(2)?);
    let mut metadata = CopcWriteMetadata::default();
    metadata.gps_standard_time = true;
    metadata.generating_software = Some("flyscan".into());
    metadata.system_identifier = Some("flyscan".into());
    metadata.scale = Some((tx.scale, ty.scale, tz.scale));
    metadata.offset = Some((tx.offset, ty.offset, tz.offset));
    copc_writer::write_source_with_cancel(
        path,
        &ScanSource(scan),
        scan.color.is_some(),
        bounds,
        &CopcWriterParams::default(),
        &metadata,
        &Stopper(flow),
    )
    .map_err(|e| copc_error(path, e))
}

/// The axis-aligned box of the points, `None` for no points.
fn bounds(scan: &Scan) -> Option<Bounds> {
    let (first, rest) = scan.points.split_first()?;
    let mut b = Bounds::point(first[0], first[1], first[2]);
    for p in rest {
        b.extend(p[0], p[1], p[2]);
    }
    Some(b)
}

/// The crate's error as the pipeline's, naming the file.
fn copc_error(path: &Path, e: copc_core::Error) -> Error {
    use copc_core::Error as E;
    match e {
        E::Cancelled => Error::Cancelled,
        E::Io { context, source } => Error::io(
            path,
            std::io::Error::new(source.kind(), format!("{context}: {source}")),
        ),
        E::InvalidInput(m) => Error::invalid(path, format!("cannot write this scan as COPC: {m}")),
        E::Unsupported(m) => Error::unsupported(path, m),
        E::InvalidData(m) | E::Las(m) => Error::invalid(path, format!("writing COPC failed: {m}")),
    }
}

/// A scan's columns as the writer's point source.
struct ScanSource<'a>(&'a Scan);

impl CopcPointSource for ScanSource<'_> {
    fn len(&self) -> usize {
        self.0.len()
    }

    fn xyz(&self, index: usize) -> copc_core::Result<(f64, f64, f64)> {
        let [x, y, z] = self.point(index)?;
        Ok((x, y, z))
    }

    fn fields_into(&self, index: usize, out: &mut CopcPointFields) -> copc_core::Result<()> {
        let [x, y, z] = self.point(index)?;
        let stored = StoredAttributes::of(self.0, index);
        let [red, green, blue] = stored.rgb.unwrap_or_default();
        *out = CopcPointFields {
            x,
            y,
            z,
            intensity: stored.intensity,
            return_number: 1,
            number_of_returns: 1,
            gps_time: stored.gps_time,
            red,
            green,
            blue,
            extra_bytes: std::mem::take(&mut out.extra_bytes),
            ..CopcPointFields::default()
        };
        out.extra_bytes.clear();
        Ok(())
    }
}

impl ScanSource<'_> {
    fn point(&self, index: usize) -> copc_core::Result<[f64; 3]> {
        self.0.points.get(index).copied().ok_or_else(|| {
            copc_core::Error::InvalidInput(format!(
                "point {index} out of range ({} points)",
                self.0.len()
            ))
        })
    }
}

/// The caller's [`Flow`] as the writer's cancel check.
struct Stopper<'a>(&'a dyn Fn() -> Flow);

impl CancelCheck for Stopper<'_> {
    fn check(&self) -> copc_core::Result<()> {
        match (self.0)() {
            Flow::Continue(()) => Ok(()),
            Flow::Break(()) => Err(copc_core::Error::Cancelled),
        }
    }
}
