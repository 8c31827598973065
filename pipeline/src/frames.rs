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
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    let (w, h, pixels) = decode_jpeg_to(path, bytes, ColorSpace::Luma)?;
    image::GrayImage::from_raw(w, h, pixels)
        .ok_or_else(|| Error::invalid(path, "image does not decode: fewer pixels than its size"))
}

/// A JPEG decoded by zune-jpeg to `colorspace` (lenient, as `image` decodes): width, height
/// and the interleaved bytes.
fn decode_jpeg_to(
    path: &Path,
    bytes: &[u8],
    colorspace: zune_jpeg::zune_core::colorspace::ColorSpace,
) -> Result<(u32, u32, Vec<u8>)> {
    use zune_jpeg::zune_core::{bytestream::ZCursor, options::DecoderOptions};
    let bad =
        |e: &dyn std::fmt::Display| Error::invalid(path, format!("image does not decode: {e}"));
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(colorspace)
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
    let channels = colorspace.num_components();
    if pixels.len() < w as usize * h as usize * channels {
        return Err(bad(&"fewer pixels than its size"));
    }
    Ok((w, h, pixels))
}

/// A panorama decoded once for both of its readers: the luma plane tracking follows, and the
/// colour that colouring reads at a few thousand pixels, kept in the decoder's own form so
/// that only those pixels are ever converted to RGB.
#[derive(Debug, Clone)]
pub struct Panorama {
    /// Exactly what [`read_panorama_luma`] gives for the same file.
    pub luma: image::GrayImage,
    colour: PanoramaColour,
}

/// The colour of a [`Panorama`], per pixel as [`read_panorama_rgb`] would give it.
#[derive(Debug, Clone)]
enum PanoramaColour {
    /// A YCbCr JPEG: the decoder's upsampled, interleaved Y Cb Cr bytes.
    YCbCr(Vec<u8>),
    /// A greyscale JPEG: its colour is its luma, repeated.
    Grey,
    /// Any other image: decoded to RGB.
    Rgb(image::RgbImage),
}

impl Panorama {
    /// A panorama from an image decoded elsewhere: luma and RGB as `image` converts them.
    pub fn from_image(img: image::DynamicImage) -> Panorama {
        Panorama {
            luma: img.to_luma8(),
            colour: PanoramaColour::Rgb(img.into_rgb8()),
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.luma.width()
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.luma.height()
    }

    /// The RGB colour of pixel (i, j), the same bytes [`read_panorama_rgb`] gives there.
    /// Panics outside the image, like `image`'s own pixel access.
    pub fn rgb(&self, i: u32, j: u32) -> [u8; 3] {
        match &self.colour {
            PanoramaColour::YCbCr(ycc) => {
                let at = 3 * (j as usize * self.luma.width() as usize + i as usize);
                ycbcr_to_rgb(ycc[at], ycc[at + 1], ycc[at + 2])
            }
            PanoramaColour::Grey => {
                let y = self.luma.get_pixel(i, j).0[0];
                [y, y, y]
            }
            PanoramaColour::Rgb(rgb) => rgb.get_pixel(i, j).0,
        }
    }
}

/// Decodes a panorama once for tracking and colouring, and checks that it is 2:1: a YCbCr
/// JPEG is decoded to YCbCr (its Y plane is the luma decode's output, its colour converted
/// later only where it is read), a greyscale JPEG to luma, any other image through `image`.
/// A JPEG in another colour space (RGB, CMYK) is decoded twice, as the two readers would.
pub fn read_panorama(path: &Path) -> Result<Panorama> {
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let panorama = if bytes.starts_with(&[0xFF, 0xD8]) {
        match jpeg_input_colorspace(path, &bytes)? {
            ColorSpace::YCbCr => decode_jpeg_ycbcr(path, &bytes)?,
            ColorSpace::Luma => Panorama {
                luma: decode_jpeg_luma(path, &bytes)?,
                colour: PanoramaColour::Grey,
            },
            _ => Panorama {
                luma: decode_jpeg_luma(path, &bytes)?,
                colour: PanoramaColour::Rgb(read_image(path)?.into_rgb8()),
            },
        }
    } else {
        Panorama::from_image(
            image::load_from_memory(&bytes)
                .map_err(|e| Error::invalid(path, format!("image does not decode: {e}")))?,
        )
    };
    check_panorama_shape(path, panorama.width(), panorama.height())?;
    Ok(panorama)
}

/// The colour space a JPEG's headers declare.
fn jpeg_input_colorspace(
    path: &Path,
    bytes: &[u8],
) -> Result<zune_jpeg::zune_core::colorspace::ColorSpace> {
    use zune_jpeg::zune_core::{bytestream::ZCursor, options::DecoderOptions};
    let options = DecoderOptions::default().set_strict_mode(false);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    decoder
        .decode_headers()
        .map_err(|e| Error::invalid(path, format!("image does not decode: {e}")))?;
    decoder
        .input_colorspace()
        .ok_or_else(|| Error::invalid(path, "image does not decode: no frame header"))
}

/// A YCbCr JPEG decoded to its (upsampled) YCbCr bytes, with the Y plane split out.
fn decode_jpeg_ycbcr(path: &Path, bytes: &[u8]) -> Result<Panorama> {
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    let (w, h, ycc) = decode_jpeg_to(path, bytes, ColorSpace::YCbCr)?;
    let luma: Vec<u8> = ycc.chunks_exact(3).map(|p| p[0]).collect();
    let luma = image::GrayImage::from_raw(w, h, luma)
        .ok_or_else(|| Error::invalid(path, "image does not decode: fewer pixels than its size"))?;
    Ok(Panorama {
        luma,
        colour: PanoramaColour::YCbCr(ycc),
    })
}

/// JFIF's full-range BT.601 YCbCr to RGB in 14-bit fixed point, rounded as the JPEG decoder
/// (zune-jpeg) rounds its RGB output, so a pixel converted here has the bytes a decode to
/// RGB gives (checked by the tests against `image`'s decode).
fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    const SHIFT: i32 = 14;
    const HALF_MINUS: i32 = (1 << (SHIFT - 1)) - 1;
    // 1.402, 0.714136, 0.344136 and 1.772 in units of 2^-14.
    const CR_TO_R: i32 = 22970;
    const CR_TO_G: i32 = -11700;
    const CB_TO_G: i32 = -5638;
    const CB_TO_B: i32 = 29032;
    let y0 = (i32::from(y) << SHIFT) + HALF_MINUS;
    let (cb, cr) = (i32::from(cb) - 128, i32::from(cr) - 128);
    let channel = |v: i32| (v >> SHIFT).clamp(0, 255) as u8;
    [
        channel(y0 + cr * CR_TO_R),
        channel(y0 + cr * CR_TO_G + cb * CB_TO_G),
        channel(y0 + cb * CB_TO_B),
    ]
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

    /// A textured test picture: smooth gradients and sharp edges in every channel.
    fn picture(w: u32, h: u32) -> image::RgbImage {
        image::RgbImage::from_fn(w, h, |i, j| {
            let edge = if (i / 5 + j / 3) % 2 == 0 { 90 } else { 0 };
            image::Rgb([
                ((i * 255) / w) as u8 ^ edge,
                ((j * 255) / h) as u8,
                ((i * 37 + j * 91) % 256) as u8,
            ])
        })
    }

    /// The one-decode panorama against the two decodes it replaces, pixel by pixel.
    fn assert_same_as_two_decodes(path: &Path) {
        let panorama = read_panorama(path).expect("one decode");
        let luma = read_panorama_luma(path).expect("luma decode");
        let rgb = read_panorama_rgb(path).expect("rgb decode");
        assert_eq!(panorama.luma, luma, "{}", path.display());
        assert_eq!((panorama.width(), panorama.height()), rgb.dimensions());
        let mut differ = 0;
        for (i, j, px) in rgb.enumerate_pixels() {
            differ += usize::from(panorama.rgb(i, j) != px.0);
        }
        assert_eq!(differ, 0, "{}: pixels whose colour differs", path.display());
    }

    #[test]
    fn one_decode_gives_the_luma_and_the_colours_of_two() {
        let dir = tempfile::tempdir().expect("tempdir");
        // 90 = the simulator's 4:4:4, 75 = its 4:2:0; width not a multiple of 16 either way.
        for (w, quality) in [(200, 90), (200, 75), (96, 60)] {
            let img = picture(w, w / 2);
            let bytes = flyscan_sim::camera::encode_jpeg(&img, quality).expect("encode");
            let path = dir.path().join(format!("sim-{w}-{quality}.jpg"));
            std::fs::write(&path, bytes).expect("write");
            assert_same_as_two_decodes(&path);
        }
        // image's own encoder (4:2:2), in colour and in grey.
        let img = picture(120, 60);
        let path = dir.path().join("image.jpg");
        img.save(&path).expect("save");
        assert_same_as_two_decodes(&path);
        let path = dir.path().join("grey.jpg");
        image::DynamicImage::ImageRgb8(img.clone())
            .into_luma8()
            .save(&path)
            .expect("save");
        assert_same_as_two_decodes(&path);
        let path = dir.path().join("lossless.png");
        img.save(&path).expect("save");
        assert_same_as_two_decodes(&path);
        // Not 2:1, and not an image.
        let path = dir.path().join("square.jpg");
        picture(64, 64).save(&path).expect("save");
        assert!(
            read_panorama(&path)
                .unwrap_err()
                .to_string()
                .contains("2:1")
        );
        let path = dir.path().join("junk.jpg");
        std::fs::write(&path, [0xFF, 0xD8, 0xFF, 0x00, 1, 2, 3]).expect("write");
        assert!(read_panorama(&path).is_err());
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
