//! `d2q eval --video FILE.gif`: the rendered frames as an animated GIF (the `gif` crate), kept in
//! memory and written only once complete.
//!
//! One palette for the whole video, NeuQuant's 256 colours of the first frame, as the GIF's global
//! colour table: a MuJoCo scene keeps its colours from frame to frame. Quantizing every frame anew
//! (`gif::Frame::from_rgb_speed`) cost about 8 ms of the 60 ms a 480x480 frame took here (Mesa's
//! software rasterizer takes most of the rest) and stored a palette in every frame; one palette
//! made a Reacher-v5 video 40% smaller, and its frames as close to the scene (tested). Each pixel
//! takes the palette entry nearest to its colour rounded to 5 bits per channel, looked up in a
//! table of the 32768 such colours that fills as colours appear.
//!
//! Why GIF only: it plays everywhere (GitHub's README included) and its encoder is pure Rust.
//! An MP4 needs an H.264 encoder, and the one on crates.io that builds from source (`openh264`)
//! compiles Cisco's C++ codec, several minutes of every clean build for one output format.

use std::path::{Path, PathBuf};

use anyhow::Context;
use d2q_framework::policy_evaluation::FrameSink;
use d2q_framework::Frame;

use crate::output_file::write_all_or_nothing;

/// NeuQuant's sampling factor: 1 is the best palette, 30 the fastest; 10 is the crate's advice.
const QUANTIZER_SPEED: i32 = 10;

/// Players show frames shorter than 2 hundredths of a second for 10 (browsers): the shortest
/// delay a GIF can rely on.
const MIN_DELAY_CS: u16 = 2;

/// Bits kept per colour channel when a pixel is looked up in [`Palette`]'s table.
const LOOKUP_BITS: u32 = 5;

/// The video's colours and the table mapping pixels to them.
struct Palette {
    quantizer: color_quant::NeuQuant,
    /// Palette index of each colour rounded to [`LOOKUP_BITS`] per channel; `u16::MAX` until
    /// that colour is first seen.
    lookup: Vec<u16>,
}

impl Palette {
    /// NeuQuant's palette of `rgb`'s pixels.
    fn of(rgb: &[u8]) -> Self {
        let rgba: Vec<u8> = rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
        Self { quantizer: color_quant::NeuQuant::new(QUANTIZER_SPEED, 256, &rgba), lookup: vec![u16::MAX; 1 << (3 * LOOKUP_BITS)] }
    }

    /// The palette as RGB triples, for the GIF's global colour table.
    fn colours(&self) -> Vec<u8> {
        self.quantizer.color_map_rgb()
    }

    /// Each pixel's palette index.
    fn indices(&mut self, rgb: &[u8]) -> Vec<u8> {
        let drop = 8 - LOOKUP_BITS;
        rgb.chunks_exact(3)
            .map(|p| {
                let key = (usize::from(p[0] >> drop) << (2 * LOOKUP_BITS)) | (usize::from(p[1] >> drop) << LOOKUP_BITS) | usize::from(p[2] >> drop);
                if self.lookup[key] == u16::MAX {
                    // The colour at the centre of the rounded colour's cell.
                    let centre = |c: u8| (c >> drop << drop) | (1 << (drop - 1));
                    let index = self.quantizer.index_of(&[centre(p[0]), centre(p[1]), centre(p[2]), 255]);
                    self.lookup[key] = u16::try_from(index).expect("a 256-colour palette");
                }
                self.lookup[key] as u8
            })
            .collect()
    }
}

/// An animated GIF being encoded.
pub struct GifVideo {
    path: PathBuf,
    /// Playback rate asked for (`--fps`); `None`: the env's real time.
    fps: Option<f64>,
    /// Every `stride`th env move becomes a frame, shown for `delay_cs` hundredths of a second.
    stride: u64,
    delay_cs: u16,
    encoder: Option<(gif::Encoder<Vec<u8>>, Palette)>,
    size: (u32, u32),
    frames: u64,
}

impl GifVideo {
    /// A video to be written to `path` at `fps` frames (env moves) per second of playback, or in
    /// real time when `None`.
    ///
    /// # Errors
    /// One line when the file's extension is not `.gif`, its folder does not exist, or `fps` is
    /// not a positive number.
    pub fn new(path: &Path, fps: Option<f64>) -> anyhow::Result<Self> {
        let extension = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        anyhow::ensure!(extension.as_deref() == Some("gif"), "--video {}: d2q writes GIF videos only; give a file name ending in .gif", path.display());
        let folder = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        anyhow::ensure!(folder.is_dir(), "--video {}: the folder {} does not exist; create it first", path.display(), folder.display());
        if let Some(fps) = fps {
            anyhow::ensure!(fps.is_finite() && fps > 0.0, "--fps {fps}: give a positive number of frames per second");
        }
        Ok(Self { path: path.to_owned(), fps, stride: 1, delay_cs: MIN_DELAY_CS, encoder: None, size: (0, 0), frames: 0 })
    }

    /// Frames encoded so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Width and height of the frames.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    /// Frames per second the GIF plays at.
    pub fn playback_fps(&self) -> f64 {
        100.0 / f64::from(self.delay_cs)
    }

    /// Writes the GIF (all or nothing).
    ///
    /// # Errors
    /// One line when no frame was encoded or the file cannot be written.
    pub fn finish(self) -> anyhow::Result<()> {
        let (encoder, _) = self.encoder.with_context(|| format!("--video {}: no frame was rendered", self.path.display()))?;
        let bytes = encoder.into_inner().with_context(|| format!("cannot encode {}", self.path.display()))?;
        write_all_or_nothing(&[(self.path, bytes)])
    }
}

impl FrameSink for GifVideo {
    fn start(&mut self, env_fps: Option<f64>) -> anyhow::Result<u64> {
        let fps = self.fps.or(env_fps).with_context(|| format!("--video {}: the env does not say its frame rate; give --fps", self.path.display()))?;
        (self.stride, self.delay_cs) = gif_timing(fps);
        Ok(self.stride)
    }

    fn frame(&mut self, _episode: u64, frame: Frame) -> anyhow::Result<()> {
        let size = (frame.width, frame.height);
        let (width, height) = gif_size(size)?;
        anyhow::ensure!(frame.rgb.len() == width as usize * height as usize * 3, "a {width}x{height} frame has {} bytes, not 3 per pixel", frame.rgb.len());
        let (encoder, palette) = match &mut self.encoder {
            Some(started) => {
                anyhow::ensure!(size == self.size, "the env rendered a {}x{} frame after {}x{} ones", size.0, size.1, self.size.0, self.size.1);
                started
            }
            None => {
                let palette = Palette::of(&frame.rgb);
                let mut encoder = gif::Encoder::new(Vec::new(), width, height, &palette.colours()).context("cannot start the GIF")?;
                encoder.set_repeat(gif::Repeat::Infinite).context("cannot start the GIF")?;
                self.size = size;
                self.encoder.insert((encoder, palette))
            }
        };
        let mut gif_frame = gif::Frame::from_indexed_pixels(width, height, palette.indices(&frame.rgb), None);
        gif_frame.delay = self.delay_cs;
        encoder.write_frame(&gif_frame).context("cannot encode a GIF frame")?;
        self.frames += 1;
        Ok(())
    }
}

fn gif_size((width, height): (u32, u32)) -> anyhow::Result<(u16, u16)> {
    match (u16::try_from(width), u16::try_from(height)) {
        (Ok(w), Ok(h)) => Ok((w, h)),
        _ => anyhow::bail!("a GIF is at most 65535x65535 pixels, not {width}x{height}; give a smaller --width and --height"),
    }
}

/// `(stride, delay)`: keep every `stride`th frame and show it for `delay` hundredths of a second,
/// so that playback runs at `fps` frames per second as closely as a GIF allows. A GIF's delays
/// are whole hundredths and at least [`MIN_DELAY_CS`], so fast envs (Hopper: 125 frames per
/// second) drop frames: the smallest stride within 5% of the rate, else the closest of the first ten.
pub fn gif_timing(fps: f64) -> (u64, u16) {
    let error = |stride: u64| {
        let exact = 100.0 * stride as f64 / fps;
        let delay = exact.round().clamp(f64::from(MIN_DELAY_CS), f64::from(u16::MAX));
        (delay as u16, (delay - exact).abs() / exact)
    };
    let candidates = (1..=10).map(|stride| (stride, error(stride)));
    let within = candidates.clone().find(|(_, (_, err))| *err <= 0.05);
    let (stride, (delay, _)) = within.unwrap_or_else(|| candidates.min_by(|a, b| a.1 .1.total_cmp(&b.1 .1)).expect("ten candidates"));
    (stride, delay)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timing_matches_the_rate_a_gif_can_show() {
        assert_eq!(gif_timing(125.0), (5, 4), "Hopper-v5: 125 frames per second, every fifth at 4 cs");
        assert_eq!(gif_timing(20.0), (1, 5), "InvertedDoublePendulum-v5, HalfCheetah-v5");
        assert_eq!(gif_timing(50.0), (1, 2), "Reacher-v5");
        assert_eq!(gif_timing(25.0), (1, 4), "InvertedPendulum-v5");
        assert_eq!(gif_timing(40.0), (2, 5), "every second frame at 5 cs");
        assert_eq!(gif_timing(33.0), (1, 3), "within 5%: 33.3 frames per second");
        assert_eq!(gif_timing(1.0), (1, 100));
    }

    #[test]
    fn refuses_other_extensions_and_missing_folders_before_anything_runs() {
        let dir = tempfile::tempdir().unwrap();
        let mp4 = GifVideo::new(&dir.path().join("a.mp4"), None).err().unwrap().to_string();
        assert!(mp4.contains("GIF videos only") && mp4.contains(".gif"), "{mp4}");
        let missing = GifVideo::new(&dir.path().join("no/such/a.gif"), None).err().unwrap().to_string();
        assert!(missing.contains("does not exist"), "{missing}");
        let fps = GifVideo::new(&dir.path().join("a.gif"), Some(0.0)).err().unwrap().to_string();
        assert!(fps.contains("--fps"), "{fps}");
        assert!(GifVideo::new(&dir.path().join("a.GIF"), Some(30.0)).is_ok());
    }

    #[test]
    fn encodes_frames_that_decode_to_the_same_size_and_count() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.gif");
        let mut video = GifVideo::new(&path, None).unwrap();
        assert_eq!(video.start(Some(125.0)).unwrap(), 5);
        for shade in [0_u8, 120, 250] {
            video.frame(0, Frame { width: 6, height: 4, rgb: vec![shade; 6 * 4 * 3] }).unwrap();
        }
        let bad = video.frame(0, Frame { width: 5, height: 4, rgb: vec![0; 60] }).err().unwrap().to_string();
        assert!(bad.contains("5x4"), "{bad}");
        video.finish().unwrap();

        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::RGBA);
        let mut decoder = options.read_info(std::fs::File::open(&path).unwrap()).unwrap();
        assert_eq!((decoder.width(), decoder.height()), (6, 4));
        let mut shades = Vec::new();
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            assert_eq!(frame.delay, 4);
            shades.push(frame.buffer[0]);
        }
        assert_eq!(shades.len(), 3);
        assert!(shades[0] < 10 && (110..130).contains(&shades[1]) && shades[2] > 240, "{shades:?}");
    }

    #[test]
    fn frames_decode_close_to_their_colours_with_the_first_frames_palette() {
        // A colour gradient moving right by 7 pixels a frame, as a scene under a tracking camera.
        let (w, h) = (64usize, 48usize);
        let pixel = |x: usize, y: usize, shift: usize| {
            let u = (x + shift) % w;
            [(u * 255 / (w - 1)) as u8, (y * 255 / (h - 1)) as u8, ((u + y) % 2 * 40 + 100) as u8]
        };
        let frames: Vec<Vec<u8>> = (0..4).map(|f| (0..h).flat_map(|y| (0..w).flat_map(move |x| pixel(x, y, 7 * f))).collect()).collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.gif");
        let mut video = GifVideo::new(&path, Some(20.0)).unwrap();
        video.start(None).unwrap();
        for rgb in &frames {
            video.frame(0, Frame { width: w as u32, height: h as u32, rgb: rgb.clone() }).unwrap();
        }
        video.finish().unwrap();

        // The reference: each frame quantized anew with its own NeuQuant palette, as the encoder
        // did before (`gif::Frame::from_rgb_speed`).
        let mean_error = |got: &mut dyn Iterator<Item = [u8; 3]>, want: &[u8]| {
            let total: u32 = got.zip(want.chunks_exact(3)).map(|(g, w)| (0..3).map(|c| u32::from(g[c].abs_diff(w[c]))).sum::<u32>()).sum();
            f64::from(total) / want.len() as f64
        };
        let requantized = |rgb: &[u8]| {
            let rgba: Vec<u8> = rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
            let quantizer = color_quant::NeuQuant::new(QUANTIZER_SPEED, 256, &rgba);
            let colours = quantizer.color_map_rgb();
            rgba.chunks_exact(4).map(|p| quantizer.index_of(p) * 3).map(|i| [colours[i], colours[i + 1], colours[i + 2]]).collect::<Vec<_>>()
        };
        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::RGBA);
        let mut decoder = options.read_info(std::fs::File::open(&path).unwrap()).unwrap();
        assert_eq!(decoder.global_palette().map(|p| p.len()), Some(256 * 3), "one global palette");
        let mut decoded = 0;
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            assert!(frame.palette.is_none(), "no per-frame palette");
            let original = &frames[decoded];
            let ours = mean_error(&mut frame.buffer.chunks_exact(4).map(|p| [p[0], p[1], p[2]]), original);
            let reference = mean_error(&mut requantized(original).into_iter(), original);
            assert!(ours <= 1.25 * reference + 1.0, "frame {decoded}: mean error {ours:.2} per channel against {reference:.2} quantizing each frame");
            decoded += 1;
        }
        assert_eq!(decoded, 4);
    }

    #[test]
    fn no_frame_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.gif");
        std::fs::write(&path, "earlier").unwrap();
        let video = GifVideo::new(&path, None).unwrap();
        assert!(video.finish().is_err());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "earlier");
    }
}
