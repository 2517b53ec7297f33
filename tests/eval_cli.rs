//! `icod eval` end to end on the real R2R val_unseen annotations and Matterport graphs vendored
//! in `data/r2r-val-unseen`, cross-checked against an independent re-implementation of R2R's
//! evaluation in plain Python (`scripts/r2r_eval_reference.py`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Arc;

use icod_distill::env::dataset::{load_graphs, read_annotations};
use icod_distill::env::NavGraph;
use icod_distill::eval::{references, to_json, Pose, Reference, TrajectoryRecord};
use serde_json::Value;

/// The workspace's one lookup of the real R2R data, shared with icod-distill's tests.
#[path = "../distill/tests/common/r2r_data.rs"]
mod r2r_data;

use r2r_data::vendored_r2r as real_r2r;

const KEYS: [&str; 7] = ["ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw"];

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn annotations() -> PathBuf {
    real_r2r().join("R2R_val_unseen.json")
}

fn connectivity() -> PathBuf {
    real_r2r().join("connectivity")
}

fn icod(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_icod-under-test"))
        .args(args)
        .output()
        .expect("run icod")
}

fn icod_eval(trajectories: &Path, json: bool) -> Output {
    let (conn, ann) = (connectivity(), annotations());
    let mut args = vec![
        "eval",
        "trajectories",
        "--connectivity",
        conn.to_str().unwrap(),
        "--annotations",
        ann.to_str().unwrap(),
        "--trajectories",
        trajectories.to_str().unwrap(),
    ];
    if json {
        args.push("--json");
    }
    icod(&args)
}

fn python_eval(trajectories: &Path) -> Output {
    Command::new("python3")
        .arg(workspace().join("scripts/r2r_eval_reference.py"))
        .arg("--connectivity")
        .arg(connectivity())
        .arg("--annotations")
        .arg(annotations())
        .arg("--trajectories")
        .arg(trajectories)
        .output()
        .expect("python3 must be installed to run the R2R reference evaluation")
}

fn json_of(out: &Output, who: &str) -> Value {
    assert!(
        out.status.success(),
        "{who} failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{who} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn assert_same(ours: &Value, reference: &Value) {
    assert_eq!(
        ours["episodes"], reference["episodes"],
        "{ours} vs {reference}"
    );
    for key in KEYS {
        let (a, b) = (
            ours[key].as_f64().unwrap(),
            reference[key].as_f64().unwrap(),
        );
        assert!((a - b).abs() < 1e-9, "{key}: icod {a} vs reference {b}");
    }
}

/// A small deterministic generator (SplitMix64) so the test needs no extra dependency.
struct Mix(u64);

impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    fn angle(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 * std::f64::consts::TAU
    }
}

fn walk(g: &NavGraph, rng: &mut Mix, path: &mut Vec<usize>, moves: usize) {
    for _ in 0..moves {
        let at = *path.last().unwrap();
        let nbs = g.neighbours(at);
        if nbs.is_empty() {
            return;
        }
        path.push(nbs[rng.below(nbs.len())].node);
    }
}

fn go_to(g: &NavGraph, path: &mut Vec<usize>, goal: usize) {
    let at = *path.last().unwrap();
    path.extend(g.shortest_path(at, goal).unwrap().into_iter().skip(1));
}

/// Valid trajectories of many kinds — random walks, the shortest path, detours that still
/// succeed, overshoots that pass the goal and stop elsewhere — with turns in place (repeated
/// viewpoints) sprinkled in.
fn varied_trajectories(
    refs: &[Reference],
    graphs: &BTreeMap<String, Arc<NavGraph>>,
    seed: u64,
) -> Vec<TrajectoryRecord> {
    let mut rng = Mix(seed);
    refs.iter()
        .map(|r| {
            let g = &graphs[&r.scan];
            let (start, goal) = (g.node(r.start()).unwrap(), g.node(r.goal()).unwrap());
            let mut path = vec![start];
            match rng.below(6) {
                0 => {}
                1 => {
                    let n = rng.below(20);
                    walk(g, &mut rng, &mut path, n)
                }
                2 => go_to(g, &mut path, goal),
                3 => {
                    let n = 1 + rng.below(4);
                    walk(g, &mut rng, &mut path, n);
                    go_to(g, &mut path, goal);
                }
                4 => {
                    go_to(g, &mut path, goal);
                    let n = 1 + rng.below(6);
                    walk(g, &mut rng, &mut path, n);
                }
                _ => {
                    // Follow the reference part way, then wander.
                    let k = 1 + rng.below(r.path.len());
                    path = r.path[..k].iter().map(|v| g.node(v).unwrap()).collect();
                    let n = rng.below(5);
                    walk(g, &mut rng, &mut path, n);
                }
            }
            let mut trajectory = Vec::new();
            for &node in &path {
                let repeats = if rng.below(3) == 0 {
                    1 + rng.below(3)
                } else {
                    1
                };
                for _ in 0..repeats {
                    let (h, e) = (rng.angle(), (rng.below(3) as f64 - 1.0) * 0.5);
                    trajectory.push(Pose::new(&g.viewpoint(node).id, h, e));
                }
            }
            TrajectoryRecord {
                instr_id: r.instr_id.clone(),
                trajectory,
            }
        })
        .collect()
}

fn val_unseen() -> (Vec<Reference>, BTreeMap<String, Arc<NavGraph>>) {
    let records = read_annotations(&annotations()).unwrap();
    let graphs = load_graphs(&connectivity(), records.iter().map(|r| r.scan.as_str())).unwrap();
    (references(&records), graphs)
}

fn write(dir: &Path, name: &str, records: &[TrajectoryRecord]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, to_json(records)).unwrap();
    p
}

#[test]
fn random_trajectories_match_the_python_reference() {
    let (refs, graphs) = val_unseen();
    assert_eq!(refs.len(), 2349);
    let tmp = tempfile::tempdir().unwrap();
    for seed in [1, 2] {
        let subs = varied_trajectories(&refs, &graphs, seed);
        let file = write(tmp.path(), &format!("varied_{seed}.json"), &subs);
        let ours = json_of(&icod_eval(&file, true), "icod eval trajectories");
        let reference = json_of(&python_eval(&file), "r2r_eval_reference.py");
        assert_same(&ours, &reference);
        assert_eq!(ours["episodes"], 2349);
        // The mix exercises every case: some succeed, some only pass by the goal, none all.
        let (sr, osr, spl) = (
            ours["sr"].as_f64().unwrap(),
            ours["osr"].as_f64().unwrap(),
            ours["spl"].as_f64().unwrap(),
        );
        assert!(0.2 < sr && sr < 0.9 && osr > sr && spl < sr, "{ours}");
    }
}

#[test]
fn baselines_on_real_val_unseen() {
    let tmp = tempfile::tempdir().unwrap();
    let data = real_r2r();
    let mut results = BTreeMap::new();
    for agent in ["stop", "random", "shortest"] {
        let out_file = tmp.path().join(format!("{agent}.json"));
        let out = icod(&[
            "eval",
            "baseline",
            "--dataset",
            data.to_str().unwrap(),
            "--split",
            "val_unseen",
            "--agent",
            agent,
            "--seed",
            "3",
            "--json",
            "--trajectories",
            out_file.to_str().unwrap(),
        ]);
        let ours = json_of(&out, &format!("icod eval baseline --agent {agent}"));
        // The trajectories written score the same through the submission path and in Python.
        let again = json_of(&icod_eval(&out_file, true), "icod eval trajectories");
        assert_eq!(ours, again);
        assert_same(
            &ours,
            &json_of(&python_eval(&out_file), "r2r_eval_reference.py"),
        );
        eprintln!("{agent}: {ours}");
        results.insert(agent, ours);
    }
    let shortest = &results["shortest"];
    assert_eq!(shortest["episodes"], 2349);
    assert_eq!(shortest["sr"], 1.0);
    assert_eq!(shortest["osr"], 1.0);
    assert_eq!(shortest["ne"], 0.0);
    assert!(
        (shortest["spl"].as_f64().unwrap() - 1.0).abs() < 1e-12,
        "{shortest}"
    );
    assert!(results["stop"]["sr"].as_f64().unwrap() < 0.05);
    assert!(results["random"]["sr"].as_f64().unwrap() < 0.1);
}

#[test]
fn table_output_is_readable() {
    let (refs, graphs) = val_unseen();
    let tmp = tempfile::tempdir().unwrap();
    let file = write(
        tmp.path(),
        "v.json",
        &varied_trajectories(&refs, &graphs, 5),
    );
    let out = icod_eval(&file, false);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("2349 episodes"), "{text}");
    for name in ["NE", "SR", "OSR", "SPL", "TL", "nDTW", "sDTW"] {
        assert!(
            text.lines().any(|l| l.trim_start().starts_with(name)),
            "{name}: {text}"
        );
    }
}

/// Runs `icod eval trajectories` on a damaged submission: exit code 2, `error: …` naming
/// `needle`; the Python reference refuses it too.
fn assert_rejected(dir: &Path, name: &str, subs: &[TrajectoryRecord], needles: &[&str]) {
    let file = write(dir, name, subs);
    let out = icod_eval(&file, true);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{name}: {stderr}");
    assert!(
        out.stdout.is_empty(),
        "{name}: printed {:?}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(stderr.starts_with("error: "), "{name}: {stderr}");
    for needle in needles {
        assert!(
            stderr.contains(needle),
            "{name}: {needle:?} not in {stderr}"
        );
    }
    assert!(
        !python_eval(&file).status.success(),
        "{name}: the reference accepted it"
    );
}

#[test]
fn invalid_submissions_exit_2_naming_the_episode() {
    let (refs, graphs) = val_unseen();
    let base = varied_trajectories(&refs, &graphs, 9);
    let tmp = tempfile::tempdir().unwrap();
    let victim = 1000;
    let id = refs[victim].instr_id.clone();
    let g = &graphs[&refs[victim].scan];
    let start = g.node(refs[victim].start()).unwrap();

    // A jump to a viewpoint of the same scan that is not a neighbour of the start.
    let far = (0..g.len())
        .find(|&n| n != start && !g.are_adjacent(start, n))
        .unwrap();
    let mut subs = base.clone();
    subs[victim].trajectory = vec![
        Pose::new(refs[victim].start(), 0.0, 0.0),
        Pose::new(&g.viewpoint(far).id, 0.0, 0.0),
    ];
    let far_id = g.viewpoint(far).id.clone();
    assert_rejected(
        tmp.path(),
        "jump.json",
        &subs,
        &[&format!("instr_id {id}"), "not adjacent", &far_id],
    );

    let mut subs = base.clone();
    subs[victim]
        .trajectory
        .push(Pose::new("0123456789abcdef0123456789abcdef", 0.0, 0.0));
    assert_rejected(
        tmp.path(),
        "unknown.json",
        &subs,
        &[
            &format!("instr_id {id}"),
            "0123456789abcdef0123456789abcdef",
        ],
    );

    let mut subs = base.clone();
    subs.remove(victim);
    assert_rejected(
        tmp.path(),
        "missing.json",
        &subs,
        &["no trajectory for 1 of 2349 episodes", &id],
    );

    let mut subs = base.clone();
    let other = g.neighbours(start)[0].node;
    subs[victim].trajectory = vec![Pose::new(&g.viewpoint(other).id, 0.0, 0.0)];
    assert_rejected(
        tmp.path(),
        "start.json",
        &subs,
        &[&format!("instr_id {id}"), "starts at"],
    );

    let mut subs = base.clone();
    subs.push(TrajectoryRecord {
        instr_id: "999999_0".into(),
        trajectory: vec![Pose::new(refs[0].start(), 0.0, 0.0)],
    });
    assert_rejected(tmp.path(), "extra.json", &subs, &["instr_id 999999_0"]);

    // Malformed JSON: the error names the file and the line.
    let file = tmp.path().join("broken.json");
    std::fs::write(
        &file,
        "[\n{\"instr_id\": \"1_0\",\n\"trajectory\": [[\"a\", 0.0]]}\n]\n",
    )
    .unwrap();
    let out = icod_eval(&file, true);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("broken.json") && stderr.contains("line 3"),
        "{stderr}"
    );
}
