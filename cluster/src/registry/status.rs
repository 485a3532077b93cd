//! The states of a run and of its phases, and the transitions between them.
//!
//! ```text
//! run:    queued ──▶ running ──▶ stopping ──▶ stopped ──▶ queued (resume)
//!           │           │            └──────▶ failed
//!           │           ├──▶ completed (every phase completed)
//!           │           └──▶ failed
//!           └──▶ stopped | failed
//! phase:  pending ──▶ running ──▶ completed (once, final)
//!                       │  ▲ └──▶ failed | stopped ──▶ running (retry / resume)
//!                       └──┘ resume after a crash
//! ```

use std::fmt;
use std::str::FromStr;

/// Where a run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RunStatus {
    /// Registered, not yet claimed by a learner.
    Queued,
    /// A learner is working on it (after a crash, until one resumes it: see
    /// [`Registry::stale_runs`](super::Registry::stale_runs)).
    Running,
    /// A stop was asked for: finish the update in hand, checkpoint, release the actors.
    Stopping,
    /// Stopped with its last checkpoint; can be queued again to resume.
    Stopped,
    /// Every phase completed. Final.
    Completed,
    /// Gave up with an error. Final.
    Failed,
}

impl RunStatus {
    pub const ALL: [RunStatus; 6] =
        [RunStatus::Queued, RunStatus::Running, RunStatus::Stopping, RunStatus::Stopped, RunStatus::Completed, RunStatus::Failed];

    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Queued => "queued",
            RunStatus::Running => "running",
            RunStatus::Stopping => "stopping",
            RunStatus::Stopped => "stopped",
            RunStatus::Completed => "completed",
            RunStatus::Failed => "failed",
        }
    }

    /// Whether `self -> to` is allowed (see the module's diagram).
    pub fn can_become(self, to: RunStatus) -> bool {
        use RunStatus::*;
        matches!(
            (self, to),
            (Queued, Running | Stopped | Failed)
                | (Running, Stopping | Completed | Failed)
                | (Stopping, Stopped | Failed)
                | (Stopped, Queued)
        )
    }

    /// Completed and failed runs never change again.
    pub fn is_final(self) -> bool {
        matches!(self, RunStatus::Completed | RunStatus::Failed)
    }

    /// Owned by a learner process: the states a crash can leave behind.
    pub fn is_active(self) -> bool {
        matches!(self, RunStatus::Running | RunStatus::Stopping)
    }
}

/// Where one phase of a run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PhaseStatus {
    Pending,
    Running,
    Completed,
    Failed,
    Stopped,
}

impl PhaseStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            PhaseStatus::Pending => "pending",
            PhaseStatus::Running => "running",
            PhaseStatus::Completed => "completed",
            PhaseStatus::Failed => "failed",
            PhaseStatus::Stopped => "stopped",
        }
    }

    /// Whether `self -> to` is allowed. `running -> running` is a resume after a crash; nothing
    /// leaves `completed`, so a phase cannot complete twice.
    pub fn can_become(self, to: PhaseStatus) -> bool {
        use PhaseStatus::*;
        matches!(
            (self, to),
            (Pending | Running | Failed | Stopped, Running) | (Running, Completed | Failed | Stopped)
        )
    }
}

macro_rules! text_enum {
    ($t:ty, $($v:ident),+) => {
        impl fmt::Display for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }
        impl FromStr for $t {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                $(if s == <$t>::$v.as_str() { return Ok(<$t>::$v); })+
                Err(format!("unknown {} `{s}`", stringify!($t)))
            }
        }
    };
}
text_enum!(RunStatus, Queued, Running, Stopping, Stopped, Completed, Failed);
text_enum!(PhaseStatus, Pending, Running, Completed, Failed, Stopped);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_round_trips_and_final_states_stay() {
        for s in RunStatus::ALL {
            assert_eq!(s.as_str().parse::<RunStatus>().unwrap(), s);
            if s.is_final() {
                assert!(RunStatus::ALL.iter().all(|&t| !s.can_become(t)), "{s} must be final");
            }
        }
        assert!(!PhaseStatus::Completed.can_become(PhaseStatus::Completed));
        assert!(!PhaseStatus::Completed.can_become(PhaseStatus::Running));
        assert!(!PhaseStatus::Pending.can_become(PhaseStatus::Completed));
    }
}
