//! open_drawer (RLBench): pull the named drawer of a chest at least 15 cm open.

use super::cabinet::{Cabinet, DRAWER_NAMES, TRAVEL};
use super::{Task, TaskInfo, TaskInstance};
use crate::Result;
use crate::scene::Scene;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub struct OpenDrawer;

const INFO: TaskInfo = TaskInfo {
    name: "open_drawer",
    variations: DRAWER_NAMES.len(),
    phrasings: &[
        "open the {drawer} drawer",
        "grip the {drawer} handle and pull the {drawer} drawer open",
        "slide the {drawer} drawer open",
    ],
    manipulated: &["{drawer}_drawer"],
    receiving: &[],
    named_by_colour: &[],
};

impl Task for OpenDrawer {
    fn info(&self) -> &'static TaskInfo {
        &INFO
    }

    fn words(&self, variation: usize) -> Vec<(&'static str, &'static str)> {
        vec![("drawer", DRAWER_NAMES[variation])]
    }

    fn build(
        &self,
        scene: &mut Scene,
        variation: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<TaskInstance> {
        let cabinet = Cabinet::spawn(
            scene,
            rng.random_range(0.3..0.42),
            rng.random_range(-0.2..0.2),
        );
        let expert = cabinet.open_actions(variation, TRAVEL - 0.02, false);
        Ok(TaskInstance {
            expert,
            success: Box::new(move |scene, _| cabinet.opening(scene, variation) > 0.15),
        })
    }
}
