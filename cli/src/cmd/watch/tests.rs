use super::*;

fn stage(name: &str, student: Option<&str>) -> StageView {
    StageView::unread(name, StageStatus::Queued, student, Some(350))
}

/// Runs a stage through a whole life at one progress read per second, the instants handed to
/// the policy as `t0 + s` seconds rather than read from the clock: what a log without a
/// terminal gets.
#[test]
fn without_a_terminal_a_stage_logs_status_changes_validations_and_sparse_progress() {
    let t0 = Instant::now();
    let mut sv = stage("s2:L>B", Some("B"));
    let mut policy = LinePolicy::default();
    let mut log: Vec<(u64, String)> = Vec::new();
    let mut at = |sv: &StageView, policy: &mut LinePolicy, s: u64| {
        for line in policy.due(sv, t0 + Duration::from_secs(s)) {
            log.push((s, line));
        }
    };
    at(&sv, &mut policy, 0);
    // Seen again (a refresh, a reconnect): nothing new, nothing printed.
    at(&sv, &mut policy, 1);
    sv.status = StageStatus::Running;
    // 350 iterations, one a second, validation every 100.
    for s in 2..=351u64 {
        let it = (s - 1) as i64;
        sv.iteration = Some(it);
        sv.loss = Some(1.0 / s as f64);
        if it % 100 == 0 {
            sv.validation = Some(Validation {
                iteration: it,
                sr: it as f64 / 1000.0,
                spl: Some(it as f64 / 2000.0),
            });
        }
        at(&sv, &mut policy, s);
    }
    sv.status = StageStatus::Succeeded;
    sv.validation = Some(Validation {
        iteration: 350,
        sr: 0.39,
        spl: Some(0.3),
    });
    at(&sv, &mut policy, 352);
    at(&sv, &mut policy, 400);

    let lines: Vec<&str> = log.iter().map(|(_, l)| l.as_str()).collect();
    let text = lines.join("\n");
    let with = |needle: &str| lines.iter().filter(|l| l.contains(needle)).count();
    assert!(lines[0].starts_with("s2:L>B       queued"), "{text}");
    assert!(lines[1].starts_with("s2:L>B       running"), "{text}");
    assert_eq!(with("queued"), 1, "{text}");
    assert_eq!(with(" succeeded "), 1, "{text}");
    assert!(lines.last().unwrap().contains("succeeded"), "{text}");
    assert!(lines.last().unwrap().contains("it 350/350"), "{text}");
    // Every validation once, the final one before the stage's end.
    let validations: Vec<&str> = lines
        .iter()
        .copied()
        .filter(|l| l.contains("validation at"))
        .collect();
    assert_eq!(validations.len(), 4, "{text}");
    assert_eq!(
        validations[0],
        "s2:L>B       validation at it 100: B val_unseen SR 10.0% SPL 5.0%"
    );
    assert!(validations[3].contains("it 350: B val_unseen SR 39.0% SPL 30.0%"));
    assert!(
        lines[lines.len() - 2].contains("validation at it 350"),
        "{text}"
    );
    // Progress: at most one line per 30 s, and some while it ran.
    let progress: Vec<u64> = log
        .iter()
        .filter(|(_, l)| l.contains(" running ") && !l.contains("validation"))
        .map(|(s, _)| *s)
        .collect();
    assert!(
        progress.windows(2).all(|w| w[1] - w[0] >= 30),
        "{progress:?}"
    );
    assert_eq!(progress.len(), 1 + 349 / 30, "{progress:?}\n{text}");
    assert!(lines.len() < 20, "{text}");
}

#[test]
fn a_stalled_stage_prints_no_repeated_progress() {
    let t0 = Instant::now();
    let mut sv = stage("s1:L", None);
    sv.status = StageStatus::Running;
    sv.iteration = Some(5);
    let mut policy = LinePolicy::default();
    assert_eq!(policy.due(&sv, t0).len(), 1);
    for s in [31, 61, 600] {
        assert!(policy.due(&sv, t0 + Duration::from_secs(s)).is_empty());
    }
    sv.iteration = Some(6);
    assert_eq!(policy.due(&sv, t0 + Duration::from_secs(601)).len(), 1);
    // S1's validation names no model.
    sv.validation = Some(Validation {
        iteration: 6,
        sr: 0.5,
        spl: None,
    });
    assert_eq!(
        policy.due(&sv, t0 + Duration::from_secs(602)),
        ["s1:L         validation at it 6: val_unseen SR 50.0%"]
    );
}
