//! Learnability of the generated tasks: a random walk fails on val_unseen, the views and
//! instructions say what a reader needs, and a reader that grounds landmark words succeeds.

use super::*;
/// R2R's success: shortest-path distance from the final viewpoint to the goal under 3 m.
fn succeeded(g: &Graph, end: usize, goal: usize) -> bool {
    g.dijkstra(end)[goal] < 3.0
}

/// SR of a uniform random walk (a random neighbour or stop, up to 15 steps) on val_unseen,
/// three walks per path as there are three episodes.
fn random_walk_sr(ds: &Dataset, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut episodes, mut successes) = (0, 0);
    for item in &ds.splits["val_unseen"] {
        let g = &ds.graphs[item["scan"].as_str().unwrap()];
        let path = path_nodes(g, item);
        for _ in 0..3 {
            let mut at = path[0];
            for _ in 0..15 {
                let choice = rng.gen_range(0..=g.adj[at].len());
                if choice == g.adj[at].len() {
                    break;
                }
                at = g.adj[at][choice];
            }
            episodes += 1;
            successes += usize::from(succeeded(g, at, path[path.len() - 1]));
        }
    }
    successes as f64 / episodes as f64
}

#[test]
fn a_random_walk_fails_on_val_unseen() {
    let ds = build(&SynthConfig::default());
    let sr = random_walk_sr(&ds, 7);
    eprintln!("random walk on val_unseen: SR {sr:.3}");
    assert!(sr < 0.2, "random walk SR {sr}");
}

/// Rebuilds house `k` and its features exactly as `generate` does.
fn internals(cfg: &SynthConfig, k: usize) -> (House, TypeVectors, Vec<Vec<f32>>) {
    let objects = object_names();
    let types = TypeVectors::draw(
        &mut sub_rng(cfg.seed, "types", 0),
        cfg.feature_dim,
        RoomKind::ALL.len(),
        objects.len(),
    );
    let scan = format!("synth_s{}_h{k}", cfg.seed);
    let house = House::generate(&mut sub_rng(cfg.seed, "house", k as u64), &scan, &objects);
    let feats = house_features(
        &house,
        &types,
        cfg.noise,
        &mut sub_rng(cfg.seed, "features", k as u64),
    );
    (house, types, feats)
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn best_object(types: &TypeVectors, v: &[f32]) -> usize {
    (0..types.objects.len())
        .max_by(|&a, &b| dot(v, &types.objects[a]).total_cmp(&dot(v, &types.objects[b])))
        .unwrap()
}

#[test]
fn the_view_the_loader_picks_for_a_neighbour_shows_that_neighbour() {
    let cfg = SynthConfig::default();
    let d = cfg.feature_dim;
    let (mut pairs, mut shown, mut here, mut viewpoints) = (0, 0, 0, 0);
    for k in 0..4 {
        let (house, types, feats) = internals(&cfg, k);
        viewpoints += house.len();
        for (v, feat) in feats.iter().enumerate() {
            let down = &feat[..d];
            here += usize::from(best_object(&types, down) == house.viewpoints[v].object);
            for &u in &house.adj[v] {
                // The loader's rule: level row, heading index round(heading / 30°) mod 12.
                let view = 12 + view_sector(house.heading(v, u));
                let row = &feat[view * d..(view + 1) * d];
                pairs += 1;
                shown += usize::from(best_object(&types, row) == house.viewpoints[u].object);
            }
        }
    }
    eprintln!("neighbour object readable in {shown}/{pairs} candidate views");
    eprintln!("own object readable in {here}/{viewpoints} downward views");
    assert!(shown as f64 >= 0.9 * pairs as f64);
    assert!(here as f64 >= 0.95 * viewpoints as f64);
}

#[test]
fn instructions_name_the_goal_and_only_turns_the_path_makes() {
    let cfg = SynthConfig::default();
    let objects = object_names();
    for k in 0..4 {
        let (house, _, _) = internals(&cfg, k);
        for (path, distance) in house.candidate_paths().into_iter().take(60) {
            let item = episode(cfg.seed, &house, &objects, &path, distance, 0);
            let goal = objects[house.viewpoints[*path.last().unwrap()].object];
            // Which ways the path turns, measured as the episode does.
            let mut before = item.heading;
            let (mut left, mut right) = (false, false);
            for w in path.windows(2) {
                let h = house.heading(w[0], w[1]);
                match language::Turn::classify(wrap_angle(h - before)) {
                    Turn::SlightLeft | Turn::Left | Turn::SharpLeft => left = true,
                    Turn::SlightRight | Turn::Right | Turn::SharpRight => right = true,
                    Turn::Straight | Turn::Around => {}
                }
                before = h;
            }
            for text in &item.instructions {
                let lower = text.to_lowercase();
                assert!(
                    lower.contains(&format!("the {goal}")),
                    "{text:?} lacks {goal}"
                );
                assert!(
                    !lower.contains("left") || left,
                    "{text:?}: no left turn on the path"
                );
                assert!(
                    !lower.contains("right") || right,
                    "{text:?}: no right turn on the path"
                );
            }
        }
    }
}

/// The rooms and objects an instruction mentions, in order, as type vectors (rooms first in
/// `vectors`' numbering, then objects); a name inside a longer one ("bed" in "bunk bed") does
/// not count. Returns (vector index, is an object).
fn mentioned_landmarks(text: &str, names: &[&str]) -> Vec<(usize, bool)> {
    let lower = text.to_lowercase();
    let bytes = lower.as_bytes();
    let boundary = |i: usize| i >= bytes.len() || !bytes[i].is_ascii_alphanumeric();
    let mut hits: Vec<(usize, usize, usize)> = Vec::new();
    for (o, name) in names.iter().enumerate() {
        for (at, _) in lower.match_indices(name) {
            let end = at + name.len();
            if (at == 0 || boundary(at - 1)) && boundary(end) {
                hits.push((at, end, o));
            }
        }
    }
    let mut out: Vec<(usize, usize)> = hits
        .iter()
        .filter(|&&(a, e, _)| {
            !hits
                .iter()
                .any(|&(a2, e2, _)| a2 <= a && e <= e2 && e2 - a2 > e - a)
        })
        .map(|&(a, _, o)| (a, o))
        .collect();
    out.sort();
    out.into_iter()
        .map(|(_, o)| (o, o >= RoomKind::ALL.len()))
        .collect()
}

/// A hand-written reader, standing in for what a trained agent must learn: it knows which type
/// vector each room and object word means (a trained agent learns this from data), reads only
/// the dataset files plus those vectors, and never sees the path. It moves to the unvisited
/// neighbour whose view best matches the next landmarks the instruction names (preferring the
/// nearest in order) and stops when the view at its feet shows the goal object; it ignores
/// turns. Its success shows the files carry what an agent needs; the random walk's failure
/// shows they do not give it away.
fn reader_sr(cfg: &SynthConfig, ds: &Dataset) -> f64 {
    let feats = load_features(&ds.path);
    let objects = object_names();
    let types = TypeVectors::draw(
        &mut sub_rng(cfg.seed, "types", 0),
        cfg.feature_dim,
        RoomKind::ALL.len(),
        objects.len(),
    );
    let names: Vec<&str> = RoomKind::ALL
        .iter()
        .map(|k| k.name())
        .chain(objects.iter().copied())
        .collect();
    let vectors: Vec<&[f32]> = types
        .rooms
        .iter()
        .chain(&types.objects)
        .map(Vec::as_slice)
        .collect();
    let d = cfg.feature_dim;
    let (mut episodes, mut successes, mut steps) = (0, 0, 0);
    for item in &ds.splits["val_unseen"] {
        let scan = item["scan"].as_str().unwrap();
        let g = &ds.graphs[scan];
        let path = path_nodes(g, item);
        let goal = path[path.len() - 1];
        for text in item["instructions"].as_array().unwrap() {
            let landmarks = mentioned_landmarks(text.as_str().unwrap(), &names);
            let last_object = landmarks
                .iter()
                .rposition(|l| l.1)
                .expect("instructions name the goal");
            let target = landmarks[last_object].0 - RoomKind::ALL.len();
            let (mut at, mut next) = (path[0], 0);
            let mut visited = BTreeSet::from([at]);
            for _ in 0..15 {
                let feat = &feats[&format!("{scan}_{}", g.ids[at])].1;
                if best_object(&types, &feat[..d]) == target {
                    break;
                }
                let choice = g.adj[at]
                    .iter()
                    .filter(|u| !visited.contains(u))
                    .map(|&u| {
                        let view = 12 + view_sector(heading_between(g.pos[at], g.pos[u]));
                        let row = &feat[view * d..(view + 1) * d];
                        let (score, matched) = (next..=last_object)
                            .map(|i| {
                                let skip = (i - next) as f32 * 0.05;
                                (dot(row, vectors[landmarks[i].0]) - skip, i)
                            })
                            .max_by(|a, b| a.0.total_cmp(&b.0))
                            .unwrap_or((0.0, next));
                        (score, matched, u)
                    })
                    .max_by(|a, b| a.0.total_cmp(&b.0));
                let Some((score, matched, u)) = choice else {
                    break;
                };
                if score > 0.6 {
                    next = (matched + 1).min(last_object);
                }
                at = u;
                visited.insert(u);
                steps += 1;
            }
            episodes += 1;
            successes += usize::from(succeeded(g, at, goal));
        }
    }
    eprintln!(
        "grounded reader: {:.2} steps per episode",
        steps as f64 / episodes as f64
    );
    successes as f64 / episodes as f64
}

#[test]
fn a_reader_that_grounds_landmark_words_succeeds_on_val_unseen() {
    let cfg = SynthConfig::default();
    let sr = reader_sr(&cfg, &build(&cfg));
    eprintln!("grounded reader on val_unseen: SR {sr:.3}");
    assert!(sr >= 0.6, "reader SR {sr}");
}

/// Statistics of the default dataset, printed for the record (`--nocapture`).
#[test]
fn default_dataset_statistics() {
    let ds = build(&SynthConfig::default());
    for (split, items) in &ds.splits {
        let (mut metres, mut edges, mut words) = (0.0, 0, 0);
        for item in items {
            metres += item["distance"].as_f64().unwrap();
            edges += item["path"].as_array().unwrap().len() - 1;
            for text in item["instructions"].as_array().unwrap() {
                words += text.as_str().unwrap().split_whitespace().count();
            }
        }
        let n = items.len() as f64;
        eprintln!(
            "{split}: {} scans, {} paths, {} episodes, {:.2} m, {:.2} steps, {:.1} words",
            scans(items).len(),
            items.len(),
            3 * items.len(),
            metres / n,
            edges as f64 / n,
            words as f64 / (3.0 * n)
        );
    }
    eprintln!(
        "{} scans, {} viewpoints",
        ds.summary.scans, ds.summary.viewpoints
    );
    eprintln!("{}", ds.splits["val_unseen"][0]["instructions"]);
    assert_eq!(ds.summary.scans, 16);
}
