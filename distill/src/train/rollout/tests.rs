use super::*;
use crate::env::graph::ConnectivityEntry;
use crate::env::graph::NavGraph;

/// A corridor a — b — c — d, 2 m apart along +y.
fn corridor() -> NavGraph {
    let n = 4;
    let entries: Vec<ConnectivityEntry> = (0..n)
        .map(|i| {
            ConnectivityEntry::at(
                ["a", "b", "c", "d"][i],
                [0.0, 2.0 * i as f64, 0.0],
                true,
                (0..n).map(|j| j + 1 == i || i + 1 == j).collect(),
            )
        })
        .collect();
    NavGraph::from_entries("corridor", &entries).unwrap()
}

fn walked_to_d(g: &NavGraph) -> EpisodeMap<'_> {
    let mut m = EpisodeMap::new(g, 1, 0, 0.0, Pose::new("a", 0.0, 0.0));
    // Visit a, b, c with stop probabilities 0.1, 0.7, 0.2, then move on to d.
    for (node, p) in [(0, 0.1), (1, 0.7), (2, 0.2)] {
        let s = m.slot_of(node);
        m.visited[s] = true;
        m.stop_prob[s] = p;
        for nb in g.neighbours(node).to_vec() {
            m.slot_of(nb.node);
        }
        let next = node + 1;
        m.travel_to(next);
    }
    m
}

#[test]
fn finishing_walks_back_to_the_most_likely_stop_through_adjacent_steps() {
    let g = corridor();
    let mut m = walked_to_d(&g);
    assert_eq!(m.at, 3);
    m.finish(true);
    assert!(m.done);
    let ids: Vec<&str> = m.trajectory.iter().map(|p| p.viewpoint.as_str()).collect();
    assert_eq!(
        ids,
        ["a", "b", "c", "d", "c", "b"],
        "back to b, one edge at a time"
    );
}

#[test]
fn the_expert_finishes_where_it_stands() {
    let g = corridor();
    let mut m = walked_to_d(&g);
    m.finish(false);
    assert_eq!(m.trajectory.last().unwrap().viewpoint, "d");
}

#[test]
fn softmax_at_matches_the_definition() {
    let p = softmax_at(&[0.0, (2f32).ln(), MASKED], 1);
    assert!((p - 2.0 / 3.0).abs() < 1e-6, "{p}");
}

const MASKED: f32 = crate::model::MASKED_LOGIT;
