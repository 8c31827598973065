//! frames.csv (`index,file,t_start,exposure_s`) and the panoramas it lists.

use crate::error::{Error, Result};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One camera frame: its image file (relative to the capture folder) and exposure window.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInfo {
    pub index: u32,
    pub file: PathBuf,
    /// Exposure start on the camera's clock, seconds.
    pub t_start_s: f64,
    pub exposure_s: f64,
}

impl FrameInfo {
    /// Middle of the exposure on the camera's clock.
    pub fn t_mid_s(&self) -> f64 {
        self.t_start_s + 0.5 * self.exposure_s
    }
}

/// Parses frames.csv; `default_exposure_s` fills an empty exposure column.
pub fn parse_frames_csv(
    text: &str,
    name: &Path,
    default_exposure_s: f64,
) -> Result<Vec<FrameInfo>> {
    parse_frames_csv_partial(text, name, Some(default_exposure_s)).map(|(frames, _)| frames)
}

/// Parses frames.csv where the exposure may be unknown (rig.json need not give one: only the
/// steps that use frame times do): an exposure neither the column nor `default_exposure_s`
/// gives is recorded as 0, and the flag answered says whether every exposure was known.
pub fn parse_frames_csv_partial(
    text: &str,
    name: &Path,
    default_exposure_s: Option<f64>,
) -> Result<(Vec<FrameInfo>, bool)> {
    let mut all_known = true;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(Error::invalid(
            name,
            "empty file: expected the header index,file,t_start,exposure_s",
        ));
    };
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |c: &str| cols.iter().position(|x| *x == c);
    let (Some(ci), Some(cf), Some(ct)) = (find("index"), find("file"), find("t_start")) else {
        return Err(Error::invalid(
            name,
            format!("header {header:?} lacks index, file or t_start"),
        ));
    };
    let ce = find("exposure_s");
    let mut out: Vec<FrameInfo> = Vec::new();
    for (lineno, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let get = |i: usize| f.get(i).copied().unwrap_or("");
        let bad = |what: &str| Error::invalid(name, format!("line {}: {what}", lineno + 1));
        let index: u32 = get(ci)
            .parse()
            .map_err(|_| bad("index is not a whole number"))?;
        let t_start_s: f64 = get(ct)
            .parse()
            .map_err(|_| bad("t_start is not a number"))?;
        let mut unknown = false;
        let exposure_s = match (ce.map(get), default_exposure_s) {
            (Some(s), _) if !s.is_empty() => {
                s.parse().map_err(|_| bad("exposure_s is not a number"))?
            }
            (_, Some(d)) => d,
            (_, None) => {
                unknown = true;
                0.0
            }
        };
        all_known &= !unknown;
        let exposure_ok = exposure_s > 0.0 || unknown;
        if !(t_start_s.is_finite() && exposure_s.is_finite() && exposure_ok) {
            return Err(bad("t_start must be finite and exposure_s positive"));
        }
        let file = get(cf);
        if file.is_empty()
            || Path::new(file).is_absolute()
            || file.split(['/', '\\']).any(|c| c == "..")
        {
            return Err(bad("file must be a relative path inside the capture"));
        }
        if let Some(prev) = out.last()
            && t_start_s <= prev.t_start_s
        {
            return Err(bad(&format!(
                "t_start {t_start_s} does not increase (previous {})",
                prev.t_start_s
            )));
        }
        out.push(FrameInfo {
            index,
            file: PathBuf::from(file),
            t_start_s,
            exposure_s,
        });
    }
    Ok((out, all_known))
}

/// Reads frames.csv from a file.
pub fn read_frames_csv(path: &Path, default_exposure_s: f64) -> Result<Vec<FrameInfo>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_frames_csv(&text, path, default_exposure_s)
}

/// Reads frames.csv from a file where the exposure may be unknown (see
/// [`parse_frames_csv_partial`]).
pub fn read_frames_csv_partial(
    path: &Path,
    default_exposure_s: Option<f64>,
) -> Result<(Vec<FrameInfo>, bool)> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_frames_csv_partial(&text, path, default_exposure_s)
}

/// frames.csv text for a list of frames.
pub fn frames_csv(frames: &[FrameInfo]) -> String {
    let mut out = String::from("index,file,t_start,exposure_s\n");
    for f in frames {
        let _ = writeln!(
            out,
            "{},{},{:.9},{:.9}",
            f.index,
            f.file.display(),
            f.t_start_s,
            f.exposure_s
        );
    }
    out
}

/// Decodes a panorama and checks that it is 2:1; the error names the file.
pub fn read_panorama_luma(path: &Path) -> Result<image::GrayImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = if bytes.starts_with(&[0xFF, 0xD8]) {
        decode_jpeg_luma(path, &bytes)?
    } else {
        image::load_from_memory(&bytes)
            .map_err(|e| Error::invalid(path, format!("image does not decode: {e}")))?
            .into_luma8()
    };
    check_panorama_shape(path, img.width(), img.height())?;
    Ok(img)
}

/// A JPEG decoded straight to its luma plane: skips the chroma upsampling and the colour
/// conversion (and back to grey) that a decode to RGB would do on every tracked frame.
fn decode_jpeg_luma(path: &Path, bytes: &[u8]) -> Result<image::GrayImage> {
    use zune_jpeg::zune_core::{
        bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions,
    };
    let bad =
        |e: &dyn std::fmt::Display| Error::invalid(path, format!("image does not decode: {e}"));
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::Luma)
        .set_strict_mode(false);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let pixels = decoder.decode().map_err(|e| bad(&e))?;
    let (w, h) = decoder
        .dimensions()
        .ok_or_else(|| bad(&"no frame header"))?;
    let (w, h) = (
        u32::try_from(w).map_err(|e| bad(&e))?,
        u32::try_from(h).map_err(|e| bad(&e))?,
    );
    image::GrayImage::from_raw(w, h, pixels).ok_or_else(|| bad(&"fewer pixels than its size"))
}

/// Decodes a colour panorama and checks that it is 2:1.
pub fn read_panorama_rgb(path: &Path) -> Result<image::RgbImage> {
    let img = read_image(path)?;
    check_panorama_shape(path, img.width(), img.height())?;
    Ok(img.into_rgb8())
}

fn read_image(path: &Path) -> Result<image::DynamicImage> {
    let reader = image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    reader
        .decode()
        .map_err(|e| Error::invalid(path, format!("image does not decode: {e}")))
}

fn check_panorama_shape(path: &Path, w: u32, h: u32) -> Result<()> {
    if w != 2 * h {
        return Err(Error::invalid(
            path,
            format!("panorama is {w}x{h}, not 2:1"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip() {
        let frames = vec![
            FrameInfo {
                index: 0,
                file: "frames/000000.jpg".into(),
                t_start_s: 100.0,
                exposure_s: 0.01,
            },
            FrameInfo {
                index: 1,
                file: "frames/000001.jpg".into(),
                t_start_s: 100.0625,
                exposure_s: 0.01,
            },
        ];
        let back =
            parse_frames_csv(&frames_csv(&frames), Path::new("frames.csv"), 0.02).expect("parse");
        assert_eq!(back, frames);
    }

    #[test]
    fn rejects_escaping_paths_and_bad_times() {
        let e = parse_frames_csv(
            "index,file,t_start\n0,../x.jpg,1\n",
            Path::new("f.csv"),
            0.01,
        );
        assert!(e.unwrap_err().to_string().contains("relative path"));
        let e = parse_frames_csv(
            "index,file,t_start\n0,a.jpg,2\n1,b.jpg,1\n",
            Path::new("f.csv"),
            0.01,
        );
        assert!(e.unwrap_err().to_string().contains("does not increase"));
        let e = parse_frames_csv(
            "index,file,t_start,exposure_s\n0,a.jpg,2,\n",
            Path::new("f.csv"),
            0.01,
        )
        .expect("ok");
        assert_eq!(e[0].exposure_s, 0.01);
    }

    #[test]
    fn an_unknown_exposure_is_flagged_not_invented() {
        let text = "index,file,t_start,exposure_s\n0,a.jpg,2,\n1,b.jpg,3,0.02\n";
        let (f, known) = parse_frames_csv_partial(text, Path::new("f.csv"), None).expect("ok");
        assert!(!known);
        assert_eq!((f[0].exposure_s, f[1].exposure_s), (0.0, 0.02));
        let (_, known) =
            parse_frames_csv_partial(text, Path::new("f.csv"), Some(0.01)).expect("ok");
        assert!(known);
        // A given exposure of 0 is still refused.
        let zero = "index,file,t_start,exposure_s\n0,a.jpg,2,0\n";
        assert!(parse_frames_csv_partial(zero, Path::new("f.csv"), None).is_err());
    }
}
