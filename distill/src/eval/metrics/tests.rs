use super::*;
use crate::env::graph::ConnectivityEntry;
use crate::eval::submission::Pose;

fn entry(id: &str, pos: [f64; 3], open: &[bool]) -> ConnectivityEntry {
    ConnectivityEntry::at(id, pos, true, open.to_vec())
}

/// A corridor with a side room, all on the floor (z = 0):
///
/// ```text
///   e (4,3)
///   |
///   a (0,0) — b (4,0) — c (8,0) — d (12,0)
/// ```
/// a–e is 5 m (diagonal): e hangs off a, not off b. Edges: a–b 4, b–c 4, c–d 4, a–e 5.
/// Shortest distances: d(a,b)=4, d(a,c)=8, d(a,d)=12, d(e,a)=5, d(e,b)=9, d(e,c)=13,
/// d(e,d)=17, d(b,d)=8, d(c,d)=4.
fn corridor() -> NavGraph {
    let t = true;
    let f = false;
    let entries = vec![
        entry("a", [0.0, 0.0, 0.0], &[f, t, f, f, t]),
        entry("b", [4.0, 0.0, 0.0], &[t, f, t, f, f]),
        entry("c", [8.0, 0.0, 0.0], &[f, t, f, t, f]),
        entry("d", [12.0, 0.0, 0.0], &[f, f, t, f, f]),
        entry("e", [0.0, 5.0, 0.0], &[t, f, f, f, f]),
    ];
    NavGraph::from_entries("corridor", &entries).unwrap()
}

fn nodes(g: &NavGraph, ids: &str) -> Vec<usize> {
    ids.chars()
        .map(|c| g.node(&c.to_string()).unwrap())
        .collect()
}

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-12, "{a} != {b}");
}

#[test]
fn perfect_trajectory() {
    let g = corridor();
    // Reference a→b→c→d (12 m), agent follows it exactly.
    let s = score_path(&g, &nodes(&g, "abcd"), &nodes(&g, "abcd"));
    close(s.ne, 0.0);
    assert!(s.success && s.oracle_success);
    close(s.oracle_error, 0.0);
    close(s.tl, 12.0);
    close(s.shortest, 12.0);
    close(s.spl, 1.0);
    close(s.dtw, 0.0);
    close(s.ndtw, 1.0);
    close(s.sdtw, 1.0);
    assert_eq!(s.steps, 3);
}

#[test]
fn repeated_viewpoints_count_once() {
    let g = corridor();
    // The agent turns in place at a and c: a a b c c c d.
    let s = score_path(&g, &nodes(&g, "abcd"), &nodes(&g, "aabcccd"));
    close(s.tl, 12.0);
    close(s.spl, 1.0);
    close(s.dtw, 0.0);
    close(s.ndtw, 1.0);
    assert_eq!(s.steps, 3);
}

#[test]
fn stopping_at_start() {
    let g = corridor();
    // Reference a→b→c→d; agent stays at a.
    // NE = 12, fail; oracle error = 12; TL = 0; SPL = 0.
    // DTW: P = [a], R = [a,b,c,d]: a must match every r: 0 + 4 + 8 + 12 = 24.
    // nDTW = exp(−24 / (3·4)) = exp(−2).
    let s = score_path(&g, &nodes(&g, "abcd"), &nodes(&g, "a"));
    close(s.ne, 12.0);
    assert!(!s.success && !s.oracle_success);
    close(s.tl, 0.0);
    close(s.spl, 0.0);
    close(s.dtw, 24.0);
    close(s.ndtw, (-2.0f64).exp());
    close(s.sdtw, 0.0);
    assert_eq!(s.steps, 0);
}

#[test]
fn detour_then_success() {
    let g = corridor();
    // Reference a→b→c→d; agent a→e→a→b→c→d: TL = 5 + 5 + 12 = 22, NE = 0.
    // SPL = 12 / 22. DTW: P = [a,e,a,b,c,d], R = [a,b,c,d]; best alignment matches
    // a–a, e–a (5), a–a, then b,c,d diagonally: DTW = 5. nDTW = exp(−5/12).
    let s = score_path(&g, &nodes(&g, "abcd"), &nodes(&g, "aeabcd"));
    close(s.ne, 0.0);
    assert!(s.success);
    close(s.tl, 22.0);
    close(s.spl, 12.0 / 22.0);
    close(s.dtw, 5.0);
    close(s.ndtw, (-5.0f64 / 12.0).exp());
    close(s.sdtw, (-5.0f64 / 12.0).exp());
    assert_eq!(s.steps, 5);
}

#[test]
fn oracle_success_but_failure() {
    let g = corridor();
    // Reference a→b→c (goal c, 8 m); agent a→b→c→d→c→b→a→e: passes the goal, stops at e.
    // NE = d(e,c) = 13 → fail; oracle error 0 → oracle success; TL = 4+4+4+4+4+4+5 = 29.
    // SPL = 0, sDTW = 0.
    // DTW with R = [a,b,c]: P = a b c d c b a e. Rows (cost of P_i against a,b,c; cumulative):
    //   a: [0, 4, 8]        → [0, 4, 12]
    //   b: [4, 0, 4]        → [4, 0, 4]
    //   c: [8, 4, 0]        → [12, 4, 0]
    //   d: [12, 8, 4]       → [24, 12, 4]
    //   c: [8, 4, 0]        → [32, 16, 4]
    //   b: [4, 0, 4]        → [36, 16, 8]
    //   a: [0, 4, 8]        → [36, 20, 16]
    //   e: [5, 9, 13]       → [41, 29, 29]
    // DTW = 29, nDTW = exp(−29/9).
    let s = score_path(&g, &nodes(&g, "abc"), &nodes(&g, "abcdcbae"));
    close(s.ne, 13.0);
    assert!(!s.success);
    close(s.oracle_error, 0.0);
    assert!(s.oracle_success);
    close(s.tl, 29.0);
    close(s.spl, 0.0);
    close(s.dtw, 29.0);
    close(s.ndtw, (-29.0f64 / 9.0).exp());
    close(s.sdtw, 0.0);
}

#[test]
fn success_within_three_metres_and_boundary() {
    let g = corridor();
    // Reference a→b (goal b, 4 m). Stopping at a: NE = 4 → fail.
    let s = score_path(&g, &nodes(&g, "ab"), &nodes(&g, "a"));
    assert!(!s.success);
    // A graph where the agent stops exactly 3 m away: SR needs NE < 3, strictly.
    let t = true;
    let f = false;
    let entries = vec![
        entry("x", [0.0, 0.0, 0.0], &[f, t, f]),
        entry("y", [3.0, 0.0, 0.0], &[t, f, t]),
        entry("z", [3.0, 2.0, 0.0], &[f, t, f]),
    ];
    let h = NavGraph::from_entries("h", &entries).unwrap();
    let ids = |s: &str| nodes(&h, s);
    // Reference x→y; agent stays at x: NE = 3 exactly → fail; oracle also 3 → fail.
    let s = score_path(&h, &ids("xy"), &ids("x"));
    close(s.ne, 3.0);
    assert!(!s.success && !s.oracle_success);
    // Reference x→y→z (5 m); agent x→y, stops 2 m short: success, TL 3 < 5, so
    // SPL = 5 / max(3, 5) = 1. DTW: P=[x,y], R=[x,y,z]: 0 + 0 + d(y,z)=2 → 2;
    // nDTW = exp(−2/9).
    let s = score_path(&h, &ids("xyz"), &ids("xy"));
    close(s.ne, 2.0);
    assert!(s.success);
    close(s.tl, 3.0);
    close(s.spl, 1.0);
    close(s.dtw, 2.0);
    close(s.ndtw, (-2.0f64 / 9.0).exp());
    close(s.sdtw, s.ndtw);
}

#[test]
fn start_equal_to_goal_uses_spl_floor() {
    let g = corridor();
    // Reference [a]; agent stays: success, TL = 0 = d: SPL = 0 / max(0, 0, 0.01) = 0.
    let s = score_path(&g, &nodes(&g, "a"), &nodes(&g, "a"));
    assert!(s.success);
    close(s.spl, 0.0);
    close(s.ndtw, 1.0);
}

fn reference(id: &str, path: &str) -> Reference {
    Reference {
        instr_id: id.into(),
        scan: "corridor".into(),
        path: path.chars().map(|c| c.to_string()).collect(),
        heading: 0.0,
    }
}

fn record(id: &str, path: &str) -> TrajectoryRecord {
    TrajectoryRecord {
        instr_id: id.into(),
        trajectory: path
            .chars()
            .map(|c| Pose {
                viewpoint: c.to_string(),
                heading: 0.0,
                elevation: 0.0,
            })
            .collect(),
    }
}

fn graphs() -> BTreeMap<String, Arc<NavGraph>> {
    BTreeMap::from([("corridor".to_string(), Arc::new(corridor()))])
}

#[test]
fn summary_averages_in_annotation_order() {
    let refs = [
        reference("1_0", "abcd"),
        reference("1_1", "abcd"),
        reference("2_0", "abc"),
    ];
    // Submission order differs from annotation order.
    let subs = [
        record("2_0", "abcdcbae"),
        record("1_1", "a"),
        record("1_0", "aabcccd"),
    ];
    let ev = evaluate(&refs, &graphs(), &subs, Coverage::All).unwrap();
    let ids: Vec<&str> = ev.episodes.iter().map(|e| e.instr_id.as_str()).collect();
    assert_eq!(ids, ["1_0", "1_1", "2_0"]);
    let s = ev.summary;
    assert_eq!(s.episodes, 3);
    close(s.ne, (0.0 + 12.0 + 13.0) / 3.0);
    close(s.sr, 1.0 / 3.0);
    close(s.osr, 2.0 / 3.0);
    close(s.spl, 1.0 / 3.0);
    close(s.tl, (12.0 + 0.0 + 29.0) / 3.0);
    close(
        s.ndtw,
        (1.0 + (-2.0f64).exp() + (-29.0f64 / 9.0).exp()) / 3.0,
    );
    close(s.sdtw, 1.0 / 3.0);
}

#[test]
fn errors_name_the_instr_id() {
    let refs = [reference("1_0", "abcd"), reference("1_1", "abcd")];
    let g = graphs();
    let err =
        |subs: &[TrajectoryRecord], cov| evaluate(&refs, &g, subs, cov).unwrap_err().to_string();
    let e = err(&[record("1_0", "abd"), record("1_1", "a")], Coverage::All);
    assert!(
        e.contains("instr_id 1_0") && e.contains("from b to d"),
        "{e}"
    );
    let mut unknown = record("1_1", "ab");
    unknown.trajectory[1].viewpoint = "zz".into();
    let e = err(&[record("1_0", "a"), unknown], Coverage::All);
    assert!(e.contains("instr_id 1_1") && e.contains("zz"), "{e}");
    let e = err(&[record("1_0", "a")], Coverage::All);
    assert!(e.contains("1 of 2") && e.contains("1_1"), "{e}");
    let e = err(&[record("1_0", "ba")], Coverage::Submitted);
    assert!(
        e.contains("instr_id 1_0") && e.contains("starts at b"),
        "{e}"
    );
    let e = err(&[record("9_0", "a")], Coverage::Submitted);
    assert!(e.contains("instr_id 9_0"), "{e}");
    let e = err(
        &[record("1_0", "a"), record("1_0", "a")],
        Coverage::Submitted,
    );
    assert!(
        e.contains("instr_id 1_0") && e.contains("more than one"),
        "{e}"
    );
    let e = err(&[record("1_0", "")], Coverage::Submitted);
    assert!(e.contains("instr_id 1_0") && e.contains("empty"), "{e}");
    let e = err(&[], Coverage::Submitted);
    assert!(e.contains("nothing to evaluate"), "{e}");
    // A subset is fine when only submitted episodes are scored.
    let ev = evaluate(&refs, &g, &[record("1_1", "ab")], Coverage::Submitted).unwrap();
    assert_eq!(ev.summary.episodes, 1);
    close(ev.summary.ne, 8.0);
}
