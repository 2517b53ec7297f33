//! The states of a chain, a stage and a lease, as the server stores them (the `CHECK`
//! constraints of `migrations/`) and every reply names them: one type each instead of string
//! literals in SQL, handlers, the CLI and tests (issue 16).

use serde::{Deserialize, Serialize};

/// A status string that is not one of its type's values.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} {value:?}: expected one of {expected}")]
pub struct UnknownStatus {
    pub what: &'static str,
    pub value: String,
    pub expected: String,
}

/// Declares a status enum: its stored and JSON spelling (snake_case), `as_str`, `ALL`,
/// `Display` and `FromStr`.
macro_rules! status_enum {
    ($(#[$meta:meta])* $name:ident, $what:literal { $($(#[$vmeta:meta])* $variant:ident => $text:literal,)+ }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[serde(rename_all = "snake_case")]
        #[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
        pub enum $name {
            $($(#[$vmeta])* $variant,)+
        }

        impl $name {
            /// Every value, in the order the type lists them.
            pub const ALL: &'static [$name] = &[$($name::$variant,)+];

            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text,)+
                }
            }

            /// The values' names, in the order of `ALL`.
            pub fn names() -> Vec<&'static str> {
                Self::ALL.iter().map(|v| v.as_str()).collect()
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.pad(self.as_str())
            }
        }

        impl std::str::FromStr for $name {
            type Err = UnknownStatus;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Self::ALL
                    .iter()
                    .copied()
                    .find(|v| v.as_str() == s)
                    .ok_or_else(|| UnknownStatus {
                        what: $what,
                        value: s.to_string(),
                        expected: Self::names().join(", "),
                    })
            }
        }
    };
}

status_enum!(
    /// A chain's status: derived from its stages, except `paused` and `canceled`, which an
    /// operator sets.
    ChainStatus, "chain status" {
        Queued => "queued",
        Running => "running",
        Paused => "paused",
        Succeeded => "succeeded",
        Failed => "failed",
        Canceled => "canceled",
    }
);

status_enum!(
    /// A stage's status: `queued` until a worker leases it, `running` while a lease holds it.
    StageStatus, "stage status" {
        Queued => "queued",
        Running => "running",
        Succeeded => "succeeded",
        Failed => "failed",
        Canceled => "canceled",
    }
);

status_enum!(
    /// A lease's status: `active` while its worker holds it; how it ended otherwise.
    LeaseStatus, "lease status" {
        Active => "active",
        Completed => "completed",
        Failed => "failed",
        Expired => "expired",
        Canceled => "canceled",
    }
);

status_enum!(
    /// An evaluation's status: `queued` until an idle worker takes it, `running` while one
    /// scores the candidate, `done` with its scores stored; `failed` after repeated errors,
    /// `discarded` when a new attempt redid the training it belonged to.
    EvaluationStatus, "evaluation status" {
        Queued => "queued",
        Running => "running",
        Done => "done",
        Failed => "failed",
        Discarded => "discarded",
    }
);

impl ChainStatus {
    /// Whether the chain has ended: nothing of it runs again.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            ChainStatus::Succeeded | ChainStatus::Failed | ChainStatus::Canceled
        )
    }
}

impl StageStatus {
    /// Whether the stage has ended.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            StageStatus::Succeeded | StageStatus::Failed | StageStatus::Canceled
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_status_round_trips_through_its_text_and_json() {
        for &s in ChainStatus::ALL {
            assert_eq!(s.as_str().parse::<ChainStatus>(), Ok(s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        for &s in StageStatus::ALL {
            assert_eq!(s.to_string().parse::<StageStatus>(), Ok(s));
            let json = serde_json::to_string(&s).unwrap();
            assert_eq!(serde_json::from_str::<StageStatus>(&json).unwrap(), s);
        }
        for &s in LeaseStatus::ALL {
            assert_eq!(s.as_str().parse::<LeaseStatus>(), Ok(s));
        }
    }

    #[test]
    fn an_unknown_status_names_the_values_it_could_be() {
        let err = "paused".parse::<StageStatus>().unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown stage status \"paused\": expected one of queued, running, succeeded, \
             failed, canceled"
        );
        assert!(ChainStatus::Paused.as_str().parse::<ChainStatus>().is_ok());
        assert!(StageStatus::Succeeded.is_final() && !StageStatus::Running.is_final());
        assert!(ChainStatus::Canceled.is_final() && !ChainStatus::Paused.is_final());
    }

    #[test]
    fn the_values_are_the_databases_check_constraints() {
        let values = |all: Vec<&str>| {
            all.iter()
                .map(|v| format!("'{v}'"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        for list in [
            values(ChainStatus::ALL.iter().map(|s| s.as_str()).collect()),
            values(StageStatus::ALL.iter().map(|s| s.as_str()).collect()),
            values(LeaseStatus::ALL.iter().map(|s| s.as_str()).collect()),
        ] {
            for sql in [
                include_str!("../../migrations/sqlite/20260101000000_initial.sql"),
                include_str!("../../migrations/postgres/20260101000000_initial.sql"),
            ] {
                assert!(
                    sql.contains(&format!("CHECK (status IN ({list}))")),
                    "{list}"
                );
            }
        }
    }
}
