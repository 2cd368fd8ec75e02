//! A chest of three drawers facing the robot (-x), each drawer a hollow tray on a
//! prismatic joint with a vertical bar handle. Shared by open_drawer, close_drawer and
//! put_item_in_drawer.

use crate::gripper::side_on;
use crate::motion::Action;
use crate::scene::{BodyKind, Joint, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::Vec3;

pub const DRAWER_NAMES: [&str; 3] = ["bottom", "middle", "top"];
/// How far a drawer slides out (m).
pub const TRAVEL: f32 = 0.22;
/// Height of each drawer slot and of the plinth under the bottom one.
const SLOT: f32 = 0.13;
const PLINTH: f32 = 0.04;
/// Outer half extents of the chest.
const HALF: Vec3 = Vec3::new(0.13, 0.16, 0.5 * (PLINTH + 3.0 * SLOT));
/// Inner half extents of a tray.
pub const TRAY_HALF: Vec3 = Vec3::new(0.11, 0.13, 0.05);
const WALL: f32 = 0.005;
const WOOD: [f32; 3] = [0.55, 0.38, 0.22];
const FRONT: [f32; 3] = [0.75, 0.6, 0.42];
const HANDLE: [f32; 3] = [0.2, 0.2, 0.22];

/// The chest's drawers: object indices and their closed poses.
pub struct Cabinet {
    pub drawers: [usize; 3],
    pub closed: [Pose; 3],
}

impl Cabinet {
    /// A chest whose front face is centred at `(front_x, y)` on the table.
    pub fn spawn(scene: &mut Scene, front_x: f32, y: f32) -> Self {
        let centre = Vec3::new(front_x + HALF.x, y, TABLE_TOP + HALF.z);
        let chest = scene.add_object(
            "chest",
            BodyKind::Fixed,
            Pose::from_translation(centre),
            &shell_parts(),
        );
        let mut drawers = [0; 3];
        let mut closed = [Pose::IDENTITY; 3];
        for (k, name) in DRAWER_NAMES.iter().enumerate() {
            // Tray origin: centre of its floor's top face.
            let local = Vec3::new(
                0.0,
                0.0,
                -HALF.z + PLINTH + k as f32 * SLOT + 2.0 * WALL + 0.002,
            );
            let pose = Pose::from_translation(centre + local);
            drawers[k] = scene.add_object(
                &format!("{name}_drawer"),
                BodyKind::Dynamic,
                pose,
                &drawer_parts(),
            );
            closed[k] = pose;
            let slide = Joint::Slide {
                axis: Vec3::NEG_X,
                limits: [0.0, TRAVEL],
                spring: None,
            };
            scene.join(chest, drawers[k], local, slide);
        }
        Self { drawers, closed }
    }

    /// How far drawer `k` is open (m).
    pub fn opening(&self, scene: &Scene, k: usize) -> f32 {
        self.closed[k].translation.x - scene.pose(self.drawers[k]).translation.x
    }

    /// World position of drawer `k`'s handle bar when closed.
    pub fn handle(&self, k: usize) -> Vec3 {
        self.closed[k].translation + handle_local()
    }

    /// The expert's keyframes to open drawer `k` by `by` metres: in front of the handle,
    /// grasp, pull (releasing at the end when `release`).
    pub fn open_actions(&self, k: usize, by: f32, release: bool) -> Vec<Action> {
        let handle = self.handle(k);
        vec![
            Action::new(side_on(handle - Vec3::X * 0.1, 0.0, false), true, false),
            Action::new(side_on(handle, 0.0, false), false, false),
            Action::new(side_on(handle - Vec3::X * by, 0.0, false), release, true),
        ]
    }

    /// The expert's keyframes to shut drawer `k`, now `out` metres open: in front of the
    /// handle, grasp, push home.
    pub fn close_actions(&self, k: usize, out: f32) -> Vec<Action> {
        let handle = self.handle(k) - Vec3::X * out;
        vec![
            Action::new(side_on(handle - Vec3::X * 0.1, 0.0, false), true, false),
            Action::new(side_on(handle, 0.0, false), false, false),
            Action::new(side_on(self.handle(k), 0.0, false), false, true),
        ]
    }
}

/// The handle bar's centre in the tray frame: 3 cm in front of the front panel,
/// halfway up it.
fn handle_local() -> Vec3 {
    Vec3::new(-HALF.x - 0.03 + WALL, 0.0, SLOT / 2.0 - 3.0 * WALL)
}

/// The chest's shell, relative to its centre: back, sides, top, plinth, and the runners
/// between the three slots.
fn shell_parts() -> Vec<Part> {
    let mut shell = vec![
        Part::cuboid(
            Vec3::new(WALL, HALF.y, HALF.z),
            Vec3::new(HALF.x - WALL, 0.0, 0.0),
            WOOD,
        ),
        Part::cuboid(
            Vec3::new(HALF.x, WALL, HALF.z),
            Vec3::new(0.0, HALF.y - WALL, 0.0),
            WOOD,
        ),
        Part::cuboid(
            Vec3::new(HALF.x, WALL, HALF.z),
            Vec3::new(0.0, -HALF.y + WALL, 0.0),
            WOOD,
        ),
        Part::cuboid(
            Vec3::new(HALF.x, HALF.y, WALL),
            Vec3::new(0.0, 0.0, HALF.z - WALL),
            WOOD,
        ),
        Part::cuboid(
            Vec3::new(HALF.x, HALF.y, PLINTH / 2.0),
            Vec3::new(0.0, 0.0, -HALF.z + PLINTH / 2.0),
            WOOD,
        ),
    ];
    for k in 1..3 {
        let z = -HALF.z + PLINTH + k as f32 * SLOT;
        shell.push(Part::cuboid(
            Vec3::new(HALF.x, HALF.y, WALL),
            Vec3::new(0.0, 0.0, z),
            WOOD,
        ));
    }
    shell
}

/// One drawer, relative to the centre of its floor's top face: floor, sides, back, a
/// front panel flush with the chest's front, and a handle (a vertical bar on two
/// stand-offs).
fn drawer_parts() -> [Part; 8] {
    let t = TRAY_HALF;
    let [left, right] = Part::side_walls(t, WALL, WOOD);
    [
        Part::cuboid(Vec3::new(t.x, t.y, WALL), Vec3::new(0.0, 0.0, -WALL), WOOD),
        left,
        right,
        Part::cuboid(
            Vec3::new(WALL, t.y, t.z),
            Vec3::new(t.x + WALL, 0.0, t.z),
            WOOD,
        ),
        Part::cuboid(
            Vec3::new(WALL, HALF.y - 2.0 * WALL, SLOT / 2.0 - 2.0 * WALL),
            Vec3::new(-HALF.x + WALL, 0.0, SLOT / 2.0 - 3.0 * WALL),
            FRONT,
        ),
        Part::cuboid(
            Vec3::new(0.01, 0.01, 0.035),
            handle_local() + Vec3::ZERO,
            HANDLE,
        ),
        Part::cuboid(
            Vec3::new(0.01, 0.008, 0.006),
            handle_local() + Vec3::new(0.02, 0.0, 0.029),
            HANDLE,
        ),
        Part::cuboid(
            Vec3::new(0.01, 0.008, 0.006),
            handle_local() + Vec3::new(0.02, 0.0, -0.029),
            HANDLE,
        ),
    ]
}
