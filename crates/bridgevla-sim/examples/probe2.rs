fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = &args[1];
    let obj = &args[2];
    let v: usize = args[3].parse().unwrap();
    let seed: u64 = args[4].parse().unwrap();
    let mut env = bridgevla_sim::Env::new(task, v, seed, 32).unwrap();
    let i = env.scene.find(obj).unwrap();
    for a in env.expert_actions().to_vec() {
        env.step(&a);
        let p = env.scene.pose(i);
        contacts(&env, i);
        println!(
            "   joints {} linvel {:?} grasp {:?}",
            env.scene.world.impulse_joints.len(),
            env.scene.world.bodies[env.scene.objects[i].body].linvel(),
            env.gripper.grasp.is_some()
        );
        if a.gripper_open && env.gripper.grasp.is_none() {
            more(&mut env, i);
            aabbs(&env, "pegs");
            aabbs(&env, obj);
        }
        println!(
            "after {:?}: {obj} {:?} yaw {:.3} success {}",
            a.pose.translation,
            p.translation,
            p.rotation.to_euler(glam::EulerRot::ZYX).0,
            env.success()
        );
    }
}
#[allow(dead_code)]
fn contacts(env: &bridgevla_sim::Env, i: usize) {
    let s = &env.scene;
    for &c in &s.objects[i].colliders {
        for pair in s.world.narrow_phase.contact_pairs_with(c) {
            if pair.has_any_active_contact() {
                let other = if pair.collider1 == c {
                    pair.collider2
                } else {
                    pair.collider1
                };
                let id =
                    bridgevla_sim::scene::collider_object_id(s.world.colliders[other].user_data);
                let pts: Vec<_> = pair
                    .manifolds()
                    .iter()
                    .flat_map(|m| m.points.iter().map(|p| p.dist))
                    .collect();
                println!(
                    "   contact {} {:?} with {}",
                    c.into_raw_parts().0,
                    pts,
                    s.objects[(id - 1) as usize].name
                );
            }
        }
    }
}
#[allow(dead_code)]
fn more(env: &mut bridgevla_sim::Env, i: usize) {
    for k in 0..5 {
        env.scene.step(20);
        let b = &env.scene.world.bodies[env.scene.objects[i].body];
        println!(
            "   +{} steps z {} sleeping {} gravity scale {} mass {}",
            (k + 1) * 20,
            b.translation().z,
            b.is_sleeping(),
            b.gravity_scale(),
            b.mass()
        );
    }
}
#[allow(dead_code)]
fn aabbs(env: &bridgevla_sim::Env, name: &str) {
    let s = &env.scene;
    let i = s.find(name).unwrap();
    for &c in &s.objects[i].colliders {
        let a = s.world.colliders[c].compute_aabb();
        println!("   {name} aabb {:?} .. {:?}", a.mins, a.maxs);
    }
}
