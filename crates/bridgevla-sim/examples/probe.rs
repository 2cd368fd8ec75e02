fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = &args[1];
    let seed: u64 = args.get(2).map_or(0, |s| s.parse().unwrap());
    let t = bridgevla_sim::task_by_name(task).unwrap();
    let v = (seed as usize * 7) % t.variations();
    let start = std::time::Instant::now();
    {
        let env = bridgevla_sim::Env::new(task, v, seed, 32).unwrap();
        println!("success at reset {}", env.success());
        for (i, o) in env.scene.objects.iter().enumerate() {
            println!("  {} {:?}", o.name, env.scene.pose(i).translation);
        }
    }
    let v: usize = args.get(3).map_or(v, |s| s.parse().unwrap());
    let demo = bridgevla_sim::record_expert(task, v, seed, 128).unwrap();
    println!(
        "{:?} frames {} success {} failure {:?} in {:?}",
        demo.episode.instructions[0],
        demo.episode.frames.len(),
        demo.success,
        demo.failure,
        start.elapsed()
    );
    println!("expert keys {:?}", demo.expert_keyframes);
    println!(
        "heur   keys {:?}",
        bridgevla_data::keyframes(&demo.episode.motion())
    );
    for &k in &demo.expert_keyframes {
        let f = &demo.episode.frames[k];
        println!(
            "  {k}: pose {:?} open {}",
            f.gripper_pose.translation, f.gripper_open
        );
    }
    let env = bridgevla_sim::Env::new(task, v, seed, 128).unwrap();
    for o in &env.scene.objects {
        println!(
            "  obj {} {:?}",
            o.name,
            env.scene
                .pose(
                    env.scene
                        .objects
                        .iter()
                        .position(|x| x.name == o.name)
                        .unwrap()
                )
                .translation
        );
    }
    let dir = std::path::Path::new("/tmp/probe").join(task);
    bridgevla_data::write_episode(&dir, &demo.episode).unwrap();
}
