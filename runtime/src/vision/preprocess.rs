//! Camera frame -> network input, straight from the borrowed frame buffer (shared memory in the
//! daemon) into a preallocated f32 NCHW tensor. No copy of the frame is made first.
//!
//! Steps, as the manifest says (PPGeo: any size -> 320x180, rows 10..170): antialiased bilinear
//! resize bit-exact with PIL's BILINEAR (see [`crate::resize`]) into a preallocated u8 image,
//! then crop, channel order fix-up and u8 -> \[0,1\]. The resampler is rebuilt only when the
//! camera's frame size changes.

use crate::error::FrameError;
use crate::manifest::Preprocessing;
use crate::resize::Resampler;

/// Largest frame side accepted (8K); anything larger is a corrupt header, not a camera.
pub const MAX_FRAME_SIDE: u32 = 8192;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum PixelFormat {
    Rgb8 = 0,
    Bgr8 = 1,
}

impl PixelFormat {
    pub fn from_code(code: u16) -> Result<Self, FrameError> {
        match code {
            0 => Ok(PixelFormat::Rgb8),
            1 => Ok(PixelFormat::Bgr8),
            other => Err(FrameError::UnsupportedFormat(other)),
        }
    }
}

/// A borrowed, validated camera frame: `height` rows of `stride` bytes, `width` 3-byte pixels each.
#[derive(Clone, Copy, Debug)]
pub struct FrameView<'a> {
    data: &'a [u8],
    width: u32,
    height: u32,
    stride: u32,
    format: PixelFormat,
}

impl<'a> FrameView<'a> {
    pub fn new(data: &'a [u8], width: u32, height: u32, stride: u32, format: PixelFormat) -> Result<Self, FrameError> {
        if width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE {
            return Err(FrameError::TooLarge { width, height, max: MAX_FRAME_SIDE });
        }
        if (stride as u64) < width as u64 * 3 {
            return Err(FrameError::StrideTooShort { stride, width });
        }
        let need = stride as usize * height as usize;
        if data.len() < need {
            return Err(FrameError::PayloadTooShort { len: data.len(), need });
        }
        Ok(FrameView { data, width, height, stride, format })
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    pub fn format(&self) -> PixelFormat {
        self.format
    }
    pub fn row(&self, y: u32) -> &'a [u8] {
        let start = y as usize * self.stride as usize;
        &self.data[start..start + self.width as usize * 3]
    }
}

pub struct Preprocessor {
    resampler: Option<Resampler>,
    resized: Vec<u8>,
    resize_width: u32,
    resize_height: u32,
    crop_top: u32,
    crop_left: u32,
    out_width: u32,
    out_height: u32,
}

impl Preprocessor {
    pub fn new(spec: &Preprocessing) -> Self {
        Preprocessor {
            resampler: None,
            resized: vec![0; spec.resize.width as usize * spec.resize.height as usize * 3],
            resize_width: spec.resize.width,
            resize_height: spec.resize.height,
            crop_top: spec.crop.top,
            crop_left: spec.crop.left,
            out_width: spec.crop.width,
            out_height: spec.crop.height,
        }
    }

    /// Number of f32 values `run` writes (3 x crop height x crop width).
    pub fn output_len(&self) -> usize {
        3 * self.out_width as usize * self.out_height as usize
    }

    /// Smallest frame accepted: the resize target. Upscaling a smaller camera would invent detail
    /// the networks were never trained on.
    pub fn min_frame(&self) -> (u32, u32) {
        (self.resize_width, self.resize_height)
    }

    /// Resize `frame` into the internal u8 image: the step that reads shared memory.
    pub fn resize(&mut self, frame: &FrameView) -> Result<(), FrameError> {
        let (min_width, min_height) = self.min_frame();
        if frame.width < min_width || frame.height < min_height {
            return Err(FrameError::TooSmall { width: frame.width, height: frame.height, min_width, min_height });
        }
        let size = (frame.width as usize, frame.height as usize);
        if self.resampler.as_ref().map(|r| r.source_size()) != Some(size) {
            self.resampler =
                Some(Resampler::new(size.0, size.1, self.resize_width as usize, self.resize_height as usize));
        }
        let resampler = self.resampler.as_mut().expect("made above");
        resampler.run(|y| frame.row(y as u32), &mut self.resized);
        Ok(())
    }

    /// Crop, reorder to RGB and scale the resized image into `out` (\[1,3,H,W\] f32 in \[0,1\]).
    pub fn write_tensor(&self, format: PixelFormat, out: &mut [f32]) {
        assert_eq!(out.len(), self.output_len(), "output tensor size");
        let (w, h) = (self.out_width as usize, self.out_height as usize);
        let plane = w * h;
        let (r, b) = match format {
            PixelFormat::Rgb8 => (0, 2),
            PixelFormat::Bgr8 => (2, 0),
        };
        let src_w = self.resize_width as usize;
        for y in 0..h {
            let start = ((y + self.crop_top as usize) * src_w + self.crop_left as usize) * 3;
            let row = &self.resized[start..start + w * 3];
            for (x, p) in row.chunks_exact(3).enumerate() {
                let i = y * w + x;
                out[i] = p[r] as f32 / 255.0;
                out[plane + i] = p[1] as f32 / 255.0;
                out[2 * plane + i] = p[b] as f32 / 255.0;
            }
        }
    }

    /// Both steps: frame -> input tensor.
    pub fn run(&mut self, frame: &FrameView, out: &mut [f32]) -> Result<(), FrameError> {
        self.resize(frame)?;
        self.write_tensor(frame.format, out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_size_frame_is_cropped_only_and_bgr_is_swapped() {
        let (w, h, stride) = (320u32, 180u32, 320 * 3 + 64);
        let mut data = vec![0u8; (stride * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let o = (y * stride + x * 3) as usize;
                data[o..o + 3].copy_from_slice(&[(x % 256) as u8, y as u8, 7]);
            }
        }
        let mut p = Preprocessor::new(&Preprocessing::ppgeo());
        let mut out = vec![0f32; p.output_len()];
        let f = FrameView::new(&data, w, h, stride, PixelFormat::Bgr8).unwrap();
        p.run(&f, &mut out).unwrap();
        let plane = 320 * 160;
        // BGR: the stored first byte is blue, so it lands in channel 2.
        assert_eq!(out[2 * plane + 5], 5.0 / 255.0);
        assert_eq!(out[plane + 5], 10.0 / 255.0); // row 0 of the crop is source row 10
        assert_eq!(out[5], 7.0 / 255.0);
    }

    #[test]
    fn malformed_frames_are_typed_errors() {
        let data = vec![0u8; 100];
        assert_eq!(
            FrameView::new(&data, 10, 10, 20, PixelFormat::Rgb8).unwrap_err(),
            FrameError::StrideTooShort { stride: 20, width: 10 }
        );
        assert_eq!(
            FrameView::new(&data, 10, 10, 30, PixelFormat::Rgb8).unwrap_err(),
            FrameError::PayloadTooShort { len: 100, need: 300 }
        );
        assert!(matches!(
            FrameView::new(&data, 100_000, 1, 300_000, PixelFormat::Rgb8),
            Err(FrameError::TooLarge { .. })
        ));
        assert_eq!(PixelFormat::from_code(9).unwrap_err(), FrameError::UnsupportedFormat(9));
        let small = vec![0u8; 100 * 50 * 3];
        let f = FrameView::new(&small, 100, 50, 300, PixelFormat::Rgb8).unwrap();
        let mut p = Preprocessor::new(&Preprocessing::ppgeo());
        let mut out = vec![0f32; p.output_len()];
        assert!(matches!(p.run(&f, &mut out), Err(FrameError::TooSmall { .. })));
    }
}
