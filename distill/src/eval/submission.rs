//! R2R submission files, the format R2R's leaderboard and `eval.py` take:
//!
//! ```json
//! [{"instr_id": "4332_0", "trajectory": [["vp", heading, elevation], …]}, …]
//! ```
//!
//! One entry per episode; the trajectory lists the agent's pose after every action, start
//! first, so a viewpoint repeats whenever the agent only turned. Headings and elevations are
//! radians; they are carried through but do not enter any metric. Other keys of an entry are
//! ignored, as `eval.py` ignores them.

use std::fmt;
use std::path::Path;

use serde::de::{self, SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::EvalError;

/// Where the agent is and which way it looks: one element of a trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    pub viewpoint: String,
    /// Radians, clockwise from +y (Matterport's convention).
    pub heading: f64,
    /// Radians, positive up.
    pub elevation: f64,
}

impl Pose {
    pub fn new(viewpoint: impl Into<String>, heading: f64, elevation: f64) -> Self {
        Pose {
            viewpoint: viewpoint.into(),
            heading,
            elevation,
        }
    }
}

impl Serialize for Pose {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut t = serializer.serialize_tuple(3)?;
        t.serialize_element(&self.viewpoint)?;
        t.serialize_element(&self.heading)?;
        t.serialize_element(&self.elevation)?;
        t.end()
    }
}

impl<'de> Deserialize<'de> for Pose {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct PoseVisitor;

        impl<'de> Visitor<'de> for PoseVisitor {
            type Value = Pose;

            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a pose [viewpoint, heading, elevation]")
            }

            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Pose, A::Error> {
                let viewpoint: String = seq
                    .next_element()?
                    .ok_or_else(|| de::Error::invalid_length(0, &self))?;
                let heading: f64 = seq
                    .next_element()?
                    .ok_or_else(|| de::Error::invalid_length(1, &self))?;
                let elevation: f64 = seq
                    .next_element()?
                    .ok_or_else(|| de::Error::invalid_length(2, &self))?;
                if seq.next_element::<de::IgnoredAny>()?.is_some() {
                    return Err(de::Error::invalid_length(4, &self));
                }
                Ok(Pose {
                    viewpoint,
                    heading,
                    elevation,
                })
            }
        }

        deserializer.deserialize_seq(PoseVisitor)
    }
}

/// One entry of a submission file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryRecord {
    pub instr_id: String,
    pub trajectory: Vec<Pose>,
}

/// Parses a submission; `path` only names the source in errors.
pub fn parse_submission(text: &str, path: &Path) -> Result<Vec<TrajectoryRecord>, EvalError> {
    serde_json::from_str(text).map_err(|e| EvalError::Json {
        path: path.to_path_buf(),
        line: e.line(),
        column: e.column(),
        message: e.to_string(),
    })
}

/// Reads a submission file; malformed JSON is reported with its line and column.
pub fn read_submission(path: &Path) -> Result<Vec<TrajectoryRecord>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_submission(&text, path)
}

/// The submission as JSON text (compact, as `eval.py`'s agents write it).
pub fn to_json(records: &[TrajectoryRecord]) -> String {
    serde_json::to_string(records).expect("trajectories serialise")
}

/// Writes a submission file.
pub fn write_submission(path: &Path, records: &[TrajectoryRecord]) -> Result<(), EvalError> {
    let mut text = to_json(records);
    text.push('\n');
    std::fs::write(path, text).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_in_r2r_format() {
        let records = vec![TrajectoryRecord {
            instr_id: "12_0".into(),
            trajectory: vec![Pose::new("a", 1.5, 0.0), Pose::new("b", 3.0, -0.5)],
        }];
        let text = to_json(&records);
        assert_eq!(
            text,
            r#"[{"instr_id":"12_0","trajectory":[["a",1.5,0.0],["b",3.0,-0.5]]}]"#
        );
        let back = parse_submission(&text, Path::new("s.json")).unwrap();
        assert_eq!(back, records);
    }

    #[test]
    fn accepts_integer_angles_and_extra_keys() {
        let text = r#"[{"instr_id": "1_2", "trajectory": [["v", 0, 1]], "score": 3}]"#;
        let r = parse_submission(text, Path::new("s.json")).unwrap();
        assert_eq!(r[0].trajectory[0], Pose::new("v", 0.0, 1.0));
    }

    #[test]
    fn malformed_json_names_file_and_line() {
        let text = "[\n{\"instr_id\": \"1_0\",\n \"trajectory\": [[\"v\", 0.0]]}\n]";
        let e = parse_submission(text, Path::new("sub.json"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("sub.json: malformed submission JSON at line 3"),
            "{e}"
        );
        assert!(e.contains("[viewpoint, heading, elevation]"), "{e}");
        let e = parse_submission("[{\"instr_id\": 1", Path::new("s.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1"), "{e}");
    }

    #[test]
    fn write_and_read_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        let records = vec![TrajectoryRecord {
            instr_id: "3_1".into(),
            trajectory: vec![Pose::new("x", 0.25, 0.0)],
        }];
        write_submission(&p, &records).unwrap();
        assert_eq!(read_submission(&p).unwrap(), records);
        let e = read_submission(&dir.path().join("none.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.json"), "{e}");
    }
}
