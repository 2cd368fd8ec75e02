//! The keyframe heuristic of PerAct/RVT/BridgeVLA and the training pairs built on it.

/// What the heuristic needs of each recorded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub gripper_open: bool,
    pub joint_velocities: Vec<f32>,
}

/// The reference's `_keypoint_discovery`: frame `i > 0` is a keyframe where the
/// gripper state changes, at the last frame, or where the arm is stopped (all joint
/// velocities within `0.1`, no keyframe from a stop in the 4 frames before, gripper
/// state equal over `i-2..=i+1`, and `i` not the second-to-last frame). If the last two
/// keyframes are adjacent, the first of them is dropped.
///
/// As the reference (Python indexing), `i - 1` and `i - 2` wrap around at the start.
pub fn keyframes(frames: &[Motion]) -> Vec<usize> {
    const STOPPING_DELTA: f32 = 0.1;
    let n = frames.len();
    let at = |i: isize| &frames[i.rem_euclid(n as isize) as usize];
    let mut keys = Vec::new();
    let Some(first) = frames.first() else {
        return keys;
    };
    let mut prev_open = first.gripper_open;
    let mut stopped_buffer: i32 = 0;
    for (i, f) in frames.iter().enumerate() {
        let ii = i as isize;
        let second_to_last = i + 2 == n;
        let gripper_unchanged = i + 2 < n
            && f.gripper_open == at(ii + 1).gripper_open
            && f.gripper_open == at(ii - 1).gripper_open
            && at(ii - 2).gripper_open == at(ii - 1).gripper_open;
        let small = f.joint_velocities.iter().all(|v| v.abs() <= STOPPING_DELTA);
        let stopped = stopped_buffer <= 0 && small && !second_to_last && gripper_unchanged;
        stopped_buffer = if stopped { 4 } else { stopped_buffer - 1 };
        let last = i + 1 == n;
        if i != 0 && (f.gripper_open != prev_open || last || stopped) {
            keys.push(i);
        }
        prev_open = f.gripper_open;
    }
    if keys.len() > 1 && keys[keys.len() - 1] - 1 == keys[keys.len() - 2] {
        keys.remove(keys.len() - 2);
    }
    keys
}

/// Training pairs `(observation frame, target keyframe)` as the reference's replay
/// buffer holds them: from every `every`-th frame `i` (demo augmentation; `every = 10`
/// in the reference), a chain `i -> k_1 -> k_2 -> ...` over the keyframes after `i`.
/// Chains overlap, so later keyframes appear more often, as in the reference.
pub fn training_pairs(keyframes: &[usize], n_frames: usize, every: usize) -> Vec<(usize, usize)> {
    let every = every.max(1);
    let mut pairs = Vec::new();
    for start in (0..n_frames.saturating_sub(1)).step_by(every) {
        let mut obs = start;
        for &k in keyframes.iter().filter(|&&k| k > start) {
            pairs.push((obs, k));
            obs = k;
        }
    }
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(spec: &[(bool, f32)]) -> Vec<Motion> {
        spec.iter()
            .map(|&(open, v)| Motion {
                gripper_open: open,
                joint_velocities: vec![v; 7],
            })
            .collect()
    }

    #[test]
    fn gripper_changes_stops_and_the_end_are_keyframes() {
        // Moving (v = 1) except a stop at frames 5..7 and the gripper closing at 10.
        let mut spec = vec![(true, 1.0); 16];
        for s in spec.iter_mut().take(8).skip(5) {
            s.1 = 0.0;
        }
        for s in spec.iter_mut().skip(10) {
            s.0 = false;
        }
        let k = keyframes(&stream(&spec));
        // 5: first stopped frame (the buffer suppresses 6 and 7); 10: gripper closes; 15: last.
        assert_eq!(k, vec![5, 10, 15]);
    }

    #[test]
    fn adjacent_final_keyframes_collapse() {
        // The gripper opens at the last frame: one keyframe, not two.
        let mut spec = vec![(false, 1.0); 10];
        spec[9].0 = true;
        let k = keyframes(&stream(&spec));
        assert_eq!(k, vec![9]);
        // It opens at frame 8 and 9 is last: 8 and 9 are adjacent, 8 is dropped.
        let mut spec = vec![(false, 1.0); 10];
        for s in spec.iter_mut().skip(8) {
            s.0 = true;
        }
        assert_eq!(keyframes(&stream(&spec)), vec![9]);
    }

    #[test]
    fn stops_need_a_steady_gripper_and_not_the_second_to_last_frame() {
        // Stopped everywhere: frame 0 stops but is never a keyframe; its buffer allows
        // the next stop at 5; 10 is second to last; 11 is last.
        let spec = vec![(true, 0.0); 12];
        let k = keyframes(&stream(&spec));
        assert_eq!(k, vec![5, 11]);
        assert!(keyframes(&[]).is_empty());
    }

    #[test]
    fn pairs_chain_from_every_tenth_frame() {
        let pairs = training_pairs(&[5, 12, 25], 26, 10);
        assert_eq!(
            pairs,
            vec![(0, 5), (5, 12), (12, 25), (10, 12), (12, 25), (20, 25)]
        );
        assert!(training_pairs(&[], 30, 10).is_empty());
    }
}
