//! Every size a user controls has a limit, here and nowhere else. A count read from a
//! file header or the command line is checked against these before anything is allocated
//! or looped over, so no input can make a command run for hours or exhaust memory.
//! The README lists them; raising one is a one-line change here.

/// Points in one cloud (a PLY file's elements, a fused observation): 20 M points is
/// about 300 MB in memory, five times four 1280x720 depth cameras.
pub const MAX_POINTS: usize = 20_000_000;

/// The side of a rendered view in pixels. The model sees 224 px views; 1024 keeps a
/// render of a dense cloud under a second (docs/results.md).
pub const MAX_VIEW_SIZE: usize = 1024;

/// The splat radius in pixels of the rendered view (`radius * size / 2`): the splat's
/// cost grows with it, and 12 px at the largest view stays under a second.
pub const MAX_SPLAT_PIXELS: f32 = 12.0;

/// The side of a simulated camera image in pixels (RLBench: 128).
pub const MAX_CAMERA_SIZE: usize = 1024;

/// The side of an image in an episode or an observation, in pixels.
pub const MAX_IMAGE_SIDE: usize = 8192;

/// Frames in one episode (RLBench's longest demos have a few hundred).
pub const MAX_FRAMES: usize = 100_000;

/// Episodes per task of one `gen` or `eval` run, and seeds of an `eval` run.
pub const MAX_EPISODES: usize = 1_000_000;

/// Checks `value <= limit`, naming what is counted.
pub fn check(what: &str, value: usize, limit: usize) -> Result<(), String> {
    if value > limit {
        Err(format!(
            "{what} is {value}, more than the limit of {limit} (bridgevla_geom::limits)"
        ))
    } else {
        Ok(())
    }
}
