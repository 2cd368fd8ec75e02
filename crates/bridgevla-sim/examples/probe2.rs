fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = &args[1];
    let obj = &args[2];
    let mut env = bridgevla_sim::Env::new(task, 0, 0, 32).unwrap();
    let i = env.scene.find(obj).unwrap();
    let acts = env.expert_actions().to_vec();
    for a in &acts {
        env.step_with(a, &mut |s, g, _| println!("  {obj} {:?} gripper {:?}", s.pose(i).translation, g.pose(s).translation));
        println!("after action: success {}", env.success());
    }
}
