//! `cargo bench -p bridgevla-sim`: the ray-cast cameras, a physics step and a whole
//! recorded expert demo, all on one core.

use bridgevla_sim::{Env, record_expert};
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

fn sim(c: &mut Criterion) {
    // The busiest scene: a chest of drawers, an item, the gripper.
    let env = Env::new("put_item_in_drawer", 0, 7, 128).unwrap_or_else(|e| panic!("{e}"));
    c.bench_function("render 4 cameras x 128^2 (put_item_in_drawer)", |b| {
        b.iter(|| black_box(env.observe()))
    });
    let pose = env.gripper.pose(&env.scene);
    c.bench_function(
        "render 4 cameras x 128^2, one BVH ray cast per pixel (reference)",
        |b| b.iter(|| black_box(env.camera_rig().render_reference(&env.scene, &pose))),
    );
    let mut env = Env::new("put_item_in_drawer", 0, 7, 128).unwrap_or_else(|e| panic!("{e}"));
    c.bench_function("physics step (put_item_in_drawer)", |b| {
        b.iter(|| env.scene.step(1))
    });
    let mut group = c.benchmark_group("demo");
    group.sample_size(10);
    group.bench_function("record expert demo, stack_blocks, 128^2 cameras", |b| {
        b.iter(|| {
            black_box(
                record_expert("stack_blocks", 0, 3, 128, &Default::default()).map(|d| d.success),
            )
        })
    });
    group.bench_function("record expert demo, stack_blocks, no cameras (16^2)", |b| {
        b.iter(|| {
            black_box(
                record_expert("stack_blocks", 0, 3, 16, &Default::default()).map(|d| d.success),
            )
        })
    });
    group.finish();
}

criterion_group!(benches, sim);
criterion_main!(benches);
