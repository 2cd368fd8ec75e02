//! The crate layers: each workspace crate may depend only on the crates before it in the
//! data flow (docs/architecture.md), and the heavy engines stay in the crates that own
//! them (the physics engine in the simulator, the ML framework out of geometry, data and
//! simulation). Reads `cargo metadata`, so a new dependency against the flow fails here.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

/// Each workspace crate and the workspace crates it may depend on (normal, dev or build).
const LAYERS: &[(&str, &[&str])] = &[
    ("bridgevla-geom", &[]),
    ("bridgevla-data", &["bridgevla-geom"]),
    ("bridgevla-model", &["bridgevla-geom"]),
    ("bridgevla-sim", &["bridgevla-geom", "bridgevla-data"]),
    // Other tools' datasets in and out: beside the simulator, on the data layer.
    ("bridgevla-rlbench", &["bridgevla-geom", "bridgevla-data"]),
    (
        "bridgevla-policy",
        &["bridgevla-geom", "bridgevla-data", "bridgevla-model"],
    ),
    (
        "bridgevla-train",
        &[
            "bridgevla-geom",
            "bridgevla-data",
            "bridgevla-model",
            "bridgevla-sim",
            "bridgevla-policy",
        ],
    ),
    (
        "bridgevla-serve",
        &[
            "bridgevla-geom",
            "bridgevla-data",
            "bridgevla-model",
            "bridgevla-policy",
        ],
    ),
    // Evaluation episodes as rerun files: after the evaluation protocol it records.
    (
        "bridgevla-record",
        &[
            "bridgevla-geom",
            "bridgevla-data",
            "bridgevla-model",
            "bridgevla-sim",
            "bridgevla-policy",
            "bridgevla-train",
        ],
    ),
    (
        "bridgevla",
        &[
            "bridgevla-geom",
            "bridgevla-data",
            "bridgevla-model",
            "bridgevla-sim",
            "bridgevla-policy",
            "bridgevla-train",
            "bridgevla-serve",
            "bridgevla-rlbench",
            "bridgevla-record",
        ],
    ),
    // The fuzzer of the readers of user files sits beside the program, over every stage.
    (
        "bridgevla-fuzz",
        &[
            "bridgevla-geom",
            "bridgevla-data",
            "bridgevla-model",
            "bridgevla-sim",
            "bridgevla-policy",
            "bridgevla-serve",
            "bridgevla-rlbench",
        ],
    ),
];

/// External crates that only the named workspace crates may depend on directly.
const ENGINES: &[(&str, &[&str])] = &[
    ("rapier3d", &["bridgevla-sim"]),
    (
        "candle-core",
        &[
            "bridgevla-model",
            "bridgevla-train",
            "bridgevla",
            "bridgevla-policy",
            "bridgevla-serve",
            "bridgevla-fuzz",
            // For candle's pickle machine only.
            "bridgevla-rlbench",
            // Its tests record a tiny model's episodes.
            "bridgevla-record",
        ],
    ),
    ("candle-nn", &["bridgevla-model", "bridgevla-train"]),
    ("re_sdk", &["bridgevla-record"]),
    ("re_sdk_types", &["bridgevla-record"]),
];

/// Workspace crates that must never reach the simulator, even through another crate:
/// what serves actions to a robot does not link the physics engine.
const NEVER_SIM: &[&str] = &[
    "bridgevla-geom",
    "bridgevla-data",
    "bridgevla-model",
    "bridgevla-policy",
    "bridgevla-serve",
];

/// Direct dependencies of each workspace crate, by name.
type Graph = BTreeMap<String, Vec<String>>;

fn workspace_graph() -> Graph {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../Cargo.toml");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--no-deps",
            "--format-version",
            "1",
            "--manifest-path",
        ])
        .arg(&manifest)
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("metadata is JSON");
    let mut graph = Graph::new();
    for package in meta["packages"].as_array().expect("packages") {
        let name = package["name"].as_str().expect("package name").to_string();
        let deps = package["dependencies"]
            .as_array()
            .expect("dependencies")
            .iter()
            .map(|d| d["name"].as_str().expect("dependency name").to_string())
            .collect();
        graph.insert(name, deps);
    }
    graph
}

/// Every rule the graph breaks, one line each.
fn violations(graph: &Graph) -> Vec<String> {
    let layers: BTreeMap<&str, &[&str]> = LAYERS.iter().copied().collect();
    let mut found = Vec::new();
    for (krate, deps) in graph {
        let Some(allowed) = layers.get(krate.as_str()) else {
            found.push(format!("{krate} has no place in LAYERS (tests/layers.rs)"));
            continue;
        };
        for dep in deps {
            let internal = layers.contains_key(dep.as_str());
            if internal && !allowed.contains(&dep.as_str()) {
                found.push(format!("{krate} depends on {dep}, against the data flow"));
            }
            if let Some((_, owners)) = ENGINES.iter().find(|(e, _)| e == dep)
                && !owners.contains(&krate.as_str())
            {
                found.push(format!(
                    "{krate} depends on {dep}, which only {owners:?} may"
                ));
            }
        }
    }
    for krate in NEVER_SIM {
        if graph.contains_key(*krate) && reaches(graph, krate, "bridgevla-sim") {
            found.push(format!(
                "{krate} reaches bridgevla-sim (the physics engine)"
            ));
        }
    }
    found
}

/// Whether `from` depends on `to`, directly or through workspace crates.
fn reaches(graph: &Graph, from: &str, to: &str) -> bool {
    let mut stack = vec![from.to_string()];
    let mut seen = Vec::new();
    while let Some(krate) = stack.pop() {
        for dep in graph.get(&krate).into_iter().flatten() {
            if dep == to {
                return true;
            }
            if !seen.contains(dep) {
                seen.push(dep.clone());
                stack.push(dep.clone());
            }
        }
    }
    false
}

#[test]
fn crates_depend_only_along_the_data_flow() {
    let graph = workspace_graph();
    assert!(
        graph.contains_key("bridgevla-geom"),
        "metadata lists the workspace: {graph:?}"
    );
    let broken = violations(&graph);
    assert!(
        broken.is_empty(),
        "crate layers broken:\n{}",
        broken.join("\n")
    );
}

#[test]
fn the_check_finds_each_kind_of_violation() {
    let graph: Graph = [
        ("bridgevla-geom", vec!["bridgevla-model"]),
        ("bridgevla-model", vec!["bridgevla-geom", "rapier3d"]),
        ("bridgevla-policy", vec!["bridgevla-data"]),
        ("bridgevla-data", vec!["bridgevla-sim"]),
        ("bridgevla-sim", vec![]),
        ("bridgevla-extra", vec![]),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.into_iter().map(String::from).collect()))
    .collect();
    let broken = violations(&graph);
    let has = |needle: &str| broken.iter().any(|line| line.contains(needle));
    assert!(
        has("bridgevla-geom depends on bridgevla-model"),
        "{broken:?}"
    );
    assert!(has("bridgevla-model depends on rapier3d"), "{broken:?}");
    assert!(has("bridgevla-data depends on bridgevla-sim"), "{broken:?}");
    assert!(has("bridgevla-policy reaches bridgevla-sim"), "{broken:?}");
    assert!(has("bridgevla-extra has no place"), "{broken:?}");
}
