//! Pictures on disk: written crash-safely ([`bridgevla_geom::atomic`]) in the format the
//! file's extension names, which is checked before anything is drawn or written (an
//! unsupported extension never truncates the file it names).

use image::{ImageError, ImageFormat, RgbImage};
use std::path::Path;

/// The format `path`'s extension names, if this build can write it.
pub fn format_of(path: &Path) -> Result<ImageFormat, ImageError> {
    let format = ImageFormat::from_path(path)?;
    if !format.writing_enabled() {
        return Err(ImageError::Unsupported(
            image::error::UnsupportedError::from_format_and_kind(
                format.into(),
                image::error::UnsupportedErrorKind::Format(format.into()),
            ),
        ));
    }
    Ok(format)
}

/// Replaces `path` with `img`, in the format of its extension.
pub fn save_rgb(path: &Path, img: &RgbImage) -> Result<(), ImageError> {
    let format = format_of(path)?;
    bridgevla_geom::atomic::write_with(path, |w| {
        img.write_to(w, format).map_err(std::io::Error::other)
    })
    .map_err(ImageError::IoError)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unsupported_extension_fails_before_the_file_is_touched() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let img = RgbImage::from_pixel(4, 3, image::Rgb([9, 8, 7]));
        // This build writes PNG only (the image crate's "png" feature).
        for name in ["k.xyz", "k", "k.gif"] {
            let path = dir.join(name);
            std::fs::write(&path, b"precious").unwrap();
            assert!(save_rgb(&path, &img).is_err(), "{name}");
            assert_eq!(std::fs::read(&path).unwrap(), b"precious", "{name}");
        }
        let path = dir.join("k.png");
        save_rgb(&path, &img).unwrap();
        assert_eq!(image::open(&path).unwrap().width(), 4);
    }
}
