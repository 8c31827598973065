//! The images of an E57 file: their descriptors (projection model, size, pose, the scan they
//! belong to) and the bytes of their blobs.

use super::{check_header, e57_error, pose_from_e57};
use crate::error::{Error, Result};
use ::e57::{E57Reader, Projection};
use nalgebra::Isometry3;
use std::io::{Read, Seek};
use std::path::Path;

/// The projection model of an E57 image, with its parameters in the standard's units.
#[derive(Debug, Clone, PartialEq)]
pub enum E57ImageKind {
    /// A picture for people (`visualReferenceRepresentation`): no camera model.
    VisualReference,
    /// `pinholeRepresentation`: focal length and pixel size in metres, principal point in
    /// pixels.
    Pinhole {
        focal_length_m: f64,
        pixel_width_m: f64,
        pixel_height_m: f64,
        principal_point_px: [f64; 2],
    },
    /// `sphericalRepresentation` (equirectangular): pixel size in radians.
    Spherical {
        pixel_width_rad: f64,
        pixel_height_rad: f64,
    },
    /// `cylindricalRepresentation`: radius and pixel height in metres, pixel width in radians,
    /// principal point row in pixels.
    Cylindrical {
        radius_m: f64,
        principal_y_px: f64,
        pixel_width_rad: f64,
        pixel_height_m: f64,
    },
}

/// One image of an E57 file, as its descriptor says (the pixels are read separately with
/// [`read_image_bytes`]).
#[derive(Debug, Clone, PartialEq)]
pub struct E57ImageInfo {
    /// Position among the file's images (what [`read_image_bytes`] takes).
    pub index: usize,
    /// The image's name, or `image_N` when it has none.
    pub name: String,
    /// The projection model; a projected image that also has a visual reference reports the
    /// projection.
    pub kind: E57ImageKind,
    /// Whether a visual reference picture is stored besides a projected one.
    pub has_visual_reference: bool,
    pub width: u32,
    pub height: u32,
    /// "jpeg" or "png".
    pub format: &'static str,
    /// Size of the encoded image in bytes.
    pub byte_len: u64,
    /// The image's pose (image frame to file frame), when the file gives one.
    pub pose: Option<Isometry3<f64>>,
    /// GUID of the scan taken with this image, when the file says.
    pub scan_guid: Option<String>,
}

/// Lists the images of an E57 file with their models, so that callers can pick a calibrated
/// panorama and tests can check the files' facts.
pub fn list_images(path: &Path) -> Result<Vec<E57ImageInfo>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    list_images_from_reader(std::io::BufReader::new(file), path)
}

/// Like [`list_images`] on any seekable byte source; `name` is used in messages only.
pub fn list_images_from_reader<R: Read + Seek>(
    mut reader: R,
    name: &Path,
) -> Result<Vec<E57ImageInfo>> {
    check_header(&mut reader, name)?;
    let e57 = E57Reader::new(reader).map_err(|e| e57_error(name, "cannot open E57", e))?;
    e57.images()
        .iter()
        .enumerate()
        .filter_map(|(i, img)| image_info(img, i, name).transpose())
        .collect()
}

/// The encoded bytes (JPEG or PNG) of the image at `index` (see [`E57ImageInfo::index`]): the
/// projected image where there is one, else the visual reference.
pub fn read_image_bytes(path: &Path, index: usize) -> Result<Vec<u8>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_image_bytes_from_reader(std::io::BufReader::new(file), path, index)
}

/// Like [`read_image_bytes`] on any seekable byte source; `name` is used in messages only.
pub fn read_image_bytes_from_reader<R: Read + Seek>(
    mut reader: R,
    name: &Path,
    index: usize,
) -> Result<Vec<u8>> {
    let len = check_header(&mut reader, name)?;
    let mut e57 = E57Reader::new(reader).map_err(|e| e57_error(name, "cannot open E57", e))?;
    let images = e57.images();
    let img = images.get(index).ok_or_else(|| {
        Error::invalid(
            name,
            format!("no image {index}: the file has {}", images.len()),
        )
    })?;
    let blob = image_blob(img)
        .ok_or_else(|| Error::invalid(name, format!("image {index} has no picture")))?
        .data
        .clone();
    if blob.length > len || blob.offset >= len {
        return Err(Error::invalid(
            name,
            format!(
                "image {index}: blob of {} bytes at offset {} lies beyond the file's {len} bytes",
                blob.length, blob.offset
            ),
        ));
    }
    let mut out = Vec::with_capacity(usize::try_from(blob.length).unwrap_or(0));
    e57.blob(&blob, &mut out)
        .map_err(|e| e57_error(name, &format!("image {index}"), e))?;
    Ok(out)
}

fn image_blob(img: &::e57::Image) -> Option<&::e57::ImageBlob> {
    match &img.projection {
        Some(Projection::Pinhole(p)) => Some(&p.blob),
        Some(Projection::Spherical(s)) => Some(&s.blob),
        Some(Projection::Cylindrical(c)) => Some(&c.blob),
        None => img.visual_reference.as_ref().map(|v| &v.blob),
    }
}

fn image_info(img: &::e57::Image, index: usize, path: &Path) -> Result<Option<E57ImageInfo>> {
    let (kind, width, height) = match &img.projection {
        Some(Projection::Pinhole(p)) => (
            E57ImageKind::Pinhole {
                focal_length_m: p.properties.focal_length,
                pixel_width_m: p.properties.pixel_width,
                pixel_height_m: p.properties.pixel_height,
                principal_point_px: [p.properties.principal_x, p.properties.principal_y],
            },
            p.properties.width,
            p.properties.height,
        ),
        Some(Projection::Spherical(s)) => (
            E57ImageKind::Spherical {
                pixel_width_rad: s.properties.pixel_width,
                pixel_height_rad: s.properties.pixel_height,
            },
            s.properties.width,
            s.properties.height,
        ),
        Some(Projection::Cylindrical(c)) => (
            E57ImageKind::Cylindrical {
                radius_m: c.properties.radius,
                principal_y_px: c.properties.principal_y,
                pixel_width_rad: c.properties.pixel_width,
                pixel_height_m: c.properties.pixel_height,
            },
            c.properties.width,
            c.properties.height,
        ),
        None => match &img.visual_reference {
            Some(v) => (
                E57ImageKind::VisualReference,
                v.properties.width,
                v.properties.height,
            ),
            None => {
                tracing::warn!(file = %path.display(), image = index, "E57 image without any picture ignored");
                return Ok(None);
            }
        },
    };
    let Some(blob) = image_blob(img) else {
        return Ok(None);
    };
    Ok(Some(E57ImageInfo {
        index,
        name: img
            .name
            .clone()
            .filter(|n| !n.trim().is_empty())
            .unwrap_or_else(|| format!("image_{index}")),
        kind,
        has_visual_reference: img.projection.is_some() && img.visual_reference.is_some(),
        width,
        height,
        format: match blob.format {
            ::e57::ImageFormat::Jpeg => "jpeg",
            ::e57::ImageFormat::Png => "png",
        },
        byte_len: blob.data.length,
        pose: img
            .transform
            .as_ref()
            .map(|t| pose_from_e57(Some(t), path, index))
            .transpose()?,
        scan_guid: img.pointcloud_guid.clone(),
    }))
}
