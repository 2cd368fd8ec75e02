//! A short campaign of every target (CI's share of the fuzzing; the README has the
//! ten-minute command): no input may panic.

use bridgevla_fuzz::{Budget, fuzz, targets};

#[test]
fn every_target_survives_a_short_campaign() {
    let scratch = tempfile::tempdir().expect("a scratch folder");
    for (name, inputs) in [
        ("ply", 20_000),
        ("episode", 2_000),
        ("checkpoint", 1_000),
        ("message", 20_000),
        ("pickle", 5_000),
        ("grounding", 3_000),
    ] {
        let target = targets::by_name(name, scratch.path()).expect("the target sets up");
        let budget = Budget {
            seconds: 120.0,
            inputs,
        };
        let findings = scratch.path().join("findings");
        let report = fuzz(&target, budget, 1, &findings, &mut |_| {}).expect("it runs");
        assert!(report.inputs > 0, "{name} ran no input");
        assert!(report.panics.is_empty(), "{name}: {:?}", report.panics);
    }
}
