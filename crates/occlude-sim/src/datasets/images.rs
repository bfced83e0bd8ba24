//! Depth and colour image decoding and writing, with size limits checked before allocating.

use super::*;

/// Read a colour image, JPEG or PNG (told apart by their signatures, not the name), as
/// 8-bit RGB: grey images are widened, alpha dropped, 16-bit PNG samples cut to their high
/// byte. Only a regular file of at most [`MAX_COLOUR_FILE_BYTES`] is read, and images over
/// [`MAX_COLOUR_PIXELS`] are refused before anything is allocated for them.
pub fn read_colour_image(path: &Path) -> Result<ColourImage> {
    let bytes = read_regular_file(path, "colour image", MAX_COLOUR_FILE_BYTES)?;
    read_colour_image_bytes(&bytes, path)
}

/// [`read_colour_image`] on a file held in memory; `path` is only used in error messages.
pub fn read_colour_image_bytes(bytes: &[u8], path: &Path) -> Result<ColourImage> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        read_colour_png(bytes, path)
    } else if bytes.starts_with(&[0xff, 0xd8]) {
        read_colour_jpeg(bytes, path)
    } else {
        Err(invalid("not a JPEG or PNG colour image (unknown signature)".into()))
    }
}

pub(super) fn check_colour_size(w: u64, h: u64, path: &Path) -> Result<()> {
    if w == 0 || h == 0 || w * h > MAX_COLOUR_PIXELS {
        return Err(DatasetError::Invalid {
            path: path.to_path_buf(),
            message: format!("image claims {w}x{h} pixels; a colour image may have 1 to {MAX_COLOUR_PIXELS}"),
        });
    }
    Ok(())
}

pub(super) fn read_colour_jpeg(bytes: &[u8], path: &Path) -> Result<ColourImage> {
    use zune_jpeg::zune_core::{bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions};
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    // The decoder's own limits also bound a height the header leaves open (DNL).
    let side = 1usize << 13;
    let options =
        DecoderOptions::default().set_max_width(side).set_max_height(side).jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    decoder.decode_headers().map_err(|e| invalid(format!("not a readable JPEG: {e:?}")))?;
    let info = decoder.info().ok_or_else(|| invalid("JPEG without a frame header".into()))?;
    let (w, h) = (info.width as u64, info.height as u64);
    check_colour_size(w, h, path)?;
    let rgb = decoder.decode().map_err(|e| invalid(format!("corrupt JPEG data: {e:?}")))?;
    // The height may only be known after decoding (DNL): take the decoder's final word.
    let info = decoder.info().ok_or_else(|| invalid("JPEG without a frame header".into()))?;
    let (w, h) = (info.width as u32, info.height as u32);
    if rgb.len() != w as usize * h as usize * 3 {
        return Err(invalid(format!("JPEG decoded to {} bytes, not the {w}x{h} RGB it claims", rgb.len())));
    }
    Ok(ColourImage { width: w, height: h, rgb })
}

pub(super) fn read_colour_png(bytes: &[u8], path: &Path) -> Result<ColourImage> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| invalid(format!("not a readable PNG: {e}")))?;
    let (hw, hh) = reader.info().size();
    check_colour_size(hw as u64, hh as u64, path)?;
    let (color, depth) = reader.output_color_type();
    let channels = match color {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(invalid("palette PNG was not expanded".into())),
    };
    if depth != png::BitDepth::Eight {
        return Err(invalid(format!("PNG samples are {} bits after expansion, expected 8", depth as u8)));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| invalid(format!("corrupt PNG data: {e}")))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let row_bytes = w * channels;
    if info.line_size < row_bytes || buf.len() < info.line_size * h {
        return Err(invalid("PNG rows are shorter than the image width".into()));
    }
    let mut rgb = Vec::with_capacity(w * h * 3);
    for row in buf.chunks_exact(info.line_size).take(h) {
        for px in row[..row_bytes].chunks_exact(channels) {
            match channels {
                1 | 2 => rgb.extend_from_slice(&[px[0]; 3]),
                _ => rgb.extend_from_slice(&px[..3]),
            }
        }
    }
    Ok(ColourImage { width: info.width, height: info.height, rgb })
}

/// Read a 16-bit single-channel PNG: `(width, height, row-major samples)`. Only a
/// regular file of at most [`MAX_DEPTH_PNG_FILE_BYTES`] is read.
pub fn read_depth_png(path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    let bytes = read_regular_file(path, "depth image", MAX_DEPTH_PNG_FILE_BYTES)?;
    read_depth_png_bytes(&bytes, path)
}

/// [`read_depth_png`] on a PNG held in memory; `path` is only used in error messages.
pub fn read_depth_png_bytes(bytes: &[u8], path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(|e| invalid(format!("not a readable PNG: {e}")))?;
    let (color, depth) = reader.output_color_type();
    if color != png::ColorType::Grayscale || depth != png::BitDepth::Sixteen {
        return Err(invalid(format!(
            "expected a 16-bit single-channel (grayscale) depth PNG, found {color:?} with {} bits per sample",
            depth as u8
        )));
    }
    // The header's size is untrusted: a 50-byte file may claim 7454 × 505 M pixels.
    // Refuse such sizes before allocating the output buffer (allocation failure aborts).
    let (hw, hh) = reader.info().size();
    if hw as u64 * hh as u64 > MAX_DEPTH_PNG_PIXELS {
        return Err(invalid(format!(
            "PNG claims {hw}x{hh} pixels, more than the {MAX_DEPTH_PNG_PIXELS} a depth image may have"
        )));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| invalid(format!("corrupt PNG data: {e}")))?;
    let (w, h) = (info.width, info.height);
    let row_bytes = w as usize * 2;
    if info.line_size < row_bytes || buf.len() < info.line_size * h as usize {
        return Err(invalid("PNG rows are shorter than the image width".into()));
    }
    let mut data = Vec::with_capacity(w as usize * h as usize);
    for row in buf.chunks_exact(info.line_size).take(h as usize) {
        data.extend(row[..row_bytes].chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])));
    }
    Ok((w, h, data))
}

/// Write a 16-bit single-channel depth PNG (the layout `read_depth_png` reads).
pub fn write_depth_png(path: &Path, width: u32, height: u32, data: &[u16]) -> Result<()> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    if data.len() != width as usize * height as usize {
        return Err(invalid(format!("{} samples for a {width}x{height} image", data.len())));
    }
    let file = std::fs::File::create(path).map_err(|e| io_error(path, e, "depth image"))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_be_bytes()).collect();
    enc.write_header().and_then(|mut w| w.write_image_data(&bytes)).map_err(|e| invalid(format!("writing PNG: {e}")))
}
