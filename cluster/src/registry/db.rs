//! The run registry: runs, their phases and their artifacts in one SQLite file (WAL mode, so
//! readers never wait for a writer), schema versioned with `PRAGMA user_version`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use rusqlite::{params, Connection, OptionalExtension, Transaction, TransactionBehavior};

use super::artifacts::{now_unix_ms, ArtifactEntry};
use super::status::{PhaseStatus, RunStatus};
use pnp_common::runspec::{Phase, RunSpec};

/// Schema migrations, in order; migration `i` takes `user_version` from `i` to `i + 1`.
/// Append only: a released migration never changes.
const MIGRATIONS: &[&str] = &[
    // 1: runs, phases, artifacts.
    r#"
    CREATE TABLE runs (
        seq               INTEGER PRIMARY KEY AUTOINCREMENT,
        id                TEXT    NOT NULL UNIQUE,
        name              TEXT    NOT NULL,
        status            TEXT    NOT NULL CHECK (status IN ('queued','running','stopping','stopped','completed','failed')),
        spec_json         TEXT    NOT NULL,
        created_unix_ms   INTEGER NOT NULL,
        updated_unix_ms   INTEGER NOT NULL,
        heartbeat_unix_ms INTEGER,
        owner             TEXT,
        attempts          INTEGER NOT NULL DEFAULT 0,
        error             TEXT
    );
    CREATE INDEX runs_by_status ON runs (status);
    CREATE TABLE phases (
        run_id           TEXT    NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
        phase            TEXT    NOT NULL CHECK (phase IN ('demos','airl-pick','airl-place','stage2','eval')),
        position         INTEGER NOT NULL,
        status           TEXT    NOT NULL CHECK (status IN ('pending','running','completed','failed','stopped')),
        started_unix_ms  INTEGER,
        finished_unix_ms INTEGER,
        attempts         INTEGER NOT NULL DEFAULT 0,
        metrics_json     TEXT,
        error            TEXT,
        PRIMARY KEY (run_id, phase)
    );
    CREATE TABLE artifacts (
        run_id          TEXT    NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
        name            TEXT    NOT NULL,
        phase           TEXT,
        sha256          TEXT    NOT NULL,
        bytes           INTEGER NOT NULL,
        written_unix_ms INTEGER NOT NULL,
        PRIMARY KEY (run_id, name)
    );
    "#,
    // 2: the `bc` phase. SQLite cannot change a CHECK constraint in place, so the phases table
    // is rebuilt with the new list and its rows copied (inside the migration's transaction).
    r#"
    CREATE TABLE phases_v2 (
        run_id           TEXT    NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
        phase            TEXT    NOT NULL CHECK (phase IN ('demos','bc','airl-pick','airl-place','stage2','eval')),
        position         INTEGER NOT NULL,
        status           TEXT    NOT NULL CHECK (status IN ('pending','running','completed','failed','stopped')),
        started_unix_ms  INTEGER,
        finished_unix_ms INTEGER,
        attempts         INTEGER NOT NULL DEFAULT 0,
        metrics_json     TEXT,
        error            TEXT,
        PRIMARY KEY (run_id, phase)
    );
    INSERT INTO phases_v2 SELECT run_id, phase, position, status, started_unix_ms, finished_unix_ms, attempts, metrics_json, error FROM phases;
    DROP TABLE phases;
    ALTER TABLE phases_v2 RENAME TO phases;
    "#,
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: u32 = MIGRATIONS.len() as u32;

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("run registry {path}: {source}")]
    Sqlite {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    #[error("run registry {path}: schema version {found} is newer than this build's {supported}; open it with a newer pnp")]
    SchemaTooNew { path: PathBuf, found: u32, supported: u32 },
    #[error("run registry {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("refusing run spec `{name}`: {message}")]
    InvalidSpec { name: String, message: String },
    #[error("unknown run `{0}`")]
    UnknownRun(String),
    #[error("run `{run_id}` has no phase `{phase}` (its phases: {phases})")]
    PhaseNotInRun { run_id: String, phase: Phase, phases: String },
    #[error("run `{run_id}`: cannot go from {from} to {to}")]
    RunTransition { run_id: String, from: RunStatus, to: RunStatus },
    #[error("run `{run_id}`, phase `{phase}`: cannot go from {from} to {to}")]
    PhaseTransition { run_id: String, phase: Phase, from: PhaseStatus, to: PhaseStatus },
    #[error("run `{run_id}`: phase `{phase}` cannot start before `{before}` completes (it is {status})")]
    PhaseOrder { run_id: String, phase: Phase, before: Phase, status: PhaseStatus },
    #[error("run `{run_id}`: phases change only while the run is running or stopping, it is {status}")]
    RunNotActive { run_id: String, status: RunStatus },
    #[error("run `{run_id}`: cannot complete while phase `{phase}` is {status}")]
    Incomplete { run_id: String, phase: Phase, status: PhaseStatus },
    #[error("run `{run_id}`: artifact `{name}` is already recorded with SHA-256 {recorded}")]
    ArtifactRecorded { run_id: String, name: String, recorded: String },
    #[error("run registry {path}: unreadable row of run `{run_id}`: {message}")]
    Corrupt { path: PathBuf, run_id: String, message: String },
}

impl RegistryError {
    /// Whether the registry's storage refused a write (full, read-only, over quota).
    pub fn storage_fault(&self) -> Option<pnp_common::atomic_file::StorageFault> {
        use pnp_common::atomic_file::StorageFault;
        use rusqlite::ErrorCode;
        match self {
            RegistryError::Sqlite { source: rusqlite::Error::SqliteFailure(f, _), .. } => match f.code {
                ErrorCode::DiskFull => Some(StorageFault::Full),
                ErrorCode::ReadOnly => Some(StorageFault::ReadOnly),
                _ => None,
            },
            RegistryError::Io { source, .. } => StorageFault::of(source),
            _ => None,
        }
    }
}

pub type Result<T, E = RegistryError> = std::result::Result<T, E>;

/// One run as the registry holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunRecord {
    /// `<seq, 6 digits>-<name>`, unique, sortable, and the run's folder name.
    pub id: String,
    pub seq: i64,
    pub name: String,
    pub status: RunStatus,
    pub spec: RunSpec,
    pub created_unix_ms: i64,
    pub updated_unix_ms: i64,
    /// Last sign of life of the owning learner; `None` before the first claim.
    pub heartbeat_unix_ms: Option<i64>,
    /// The learner that claimed it last (free text: host and process id).
    pub owner: Option<String>,
    /// Times claimed: 1 after the first start, +1 per resume.
    pub attempts: u32,
    pub error: Option<String>,
}

/// One phase of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseRecord {
    pub run_id: String,
    pub phase: Phase,
    pub status: PhaseStatus,
    pub started_unix_ms: Option<i64>,
    pub finished_unix_ms: Option<i64>,
    /// Times started: +1 per start or resume.
    pub attempts: u32,
    /// The summary the phase ended with (free-form JSON object).
    pub metrics: Option<serde_json::Value>,
    pub error: Option<String>,
    /// The artifacts the phase recorded, by name.
    pub artifacts: Vec<ArtifactRecord>,
}

/// An artifact as the registry recorded it.
#[derive(Debug, Clone, PartialEq)]
pub struct ArtifactRecord {
    pub run_id: String,
    pub phase: Option<Phase>,
    pub entry: ArtifactEntry,
}

/// The run registry on one SQLite file. One `Registry` per thread (a connection is not
/// shared between threads); any number of them, in any number of processes, on one file.
pub struct Registry {
    conn: Connection,
    path: PathBuf,
}

const RUN_COLUMNS: &str = "id, seq, name, status, spec_json, created_unix_ms, updated_unix_ms, heartbeat_unix_ms, owner, attempts, error";

impl Registry {
    /// Opens (creating if needed) the registry at `path`, in WAL mode, migrated to
    /// [`SCHEMA_VERSION`]. Refuses a file written by a newer schema.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| RegistryError::Io { path: dir.to_path_buf(), source })?;
        }
        let conn = Connection::open(&path).map_err(|source| RegistryError::Sqlite { path: path.clone(), source })?;
        let reg = Self { conn, path };
        reg.configure()?;
        reg.migrate()?;
        Ok(reg)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn sql<T>(&self, r: rusqlite::Result<T>) -> Result<T> {
        r.map_err(|source| RegistryError::Sqlite { path: self.path.clone(), source })
    }

    fn configure(&self) -> Result<()> {
        // Wait for another writer instead of failing at once.
        self.sql(self.conn.busy_timeout(Duration::from_secs(10)))?;
        let mode: String = self.sql(self.conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0)))?;
        debug_assert_eq!(mode.to_ascii_lowercase(), "wal");
        // FULL: a committed transaction survives a power cut, not only a process crash.
        self.sql(self.conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;"))
    }

    /// The schema version of the file (`PRAGMA user_version`).
    pub fn schema_version(&self) -> Result<u32> {
        self.sql(self.conn.query_row("PRAGMA user_version", [], |r| r.get(0)))
    }

    /// The journal mode SQLite reports (`wal`).
    pub fn journal_mode(&self) -> Result<String> {
        self.sql(self.conn.query_row("PRAGMA journal_mode", [], |r| r.get(0)))
    }

    fn migrate(&self) -> Result<()> {
        loop {
            let tx = self.immediate()?;
            let found: u32 = tx.query_row("PRAGMA user_version", [], |r| r.get(0)).map_err(|source| RegistryError::Sqlite { path: self.path.clone(), source })?;
            if found > SCHEMA_VERSION {
                return Err(RegistryError::SchemaTooNew { path: self.path.clone(), found, supported: SCHEMA_VERSION });
            }
            if found == SCHEMA_VERSION {
                return Ok(());
            }
            // Inside the transaction: a crash mid-migration leaves the old version whole.
            let step = tx
                .execute_batch(MIGRATIONS[found as usize])
                .and_then(|_| tx.execute_batch(&format!("PRAGMA user_version = {}", found + 1)))
                .and_then(|_| tx.commit());
            step.map_err(|source| RegistryError::Sqlite { path: self.path.clone(), source })?;
        }
    }

    fn immediate(&self) -> Result<Transaction<'_>> {
        // IMMEDIATE takes the write lock at the start, so read-check-write steps cannot race.
        self.sql(Transaction::new_unchecked(&self.conn, TransactionBehavior::Immediate))
    }

    /// Registers a run (status `queued`, every phase `pending`) and returns it. The spec is
    /// validated first and stored as JSON.
    pub fn create_run(&self, spec: &RunSpec) -> Result<RunRecord> {
        spec.validate().map_err(|e| RegistryError::InvalidSpec { name: spec.name.clone(), message: e.message })?;
        if let (Some(from), Some(&first)) = (&spec.from_run, spec.phases.first()) {
            // The phase before the first must be done where `from_run` points.
            let before = first.feeds_from().expect("validated: a from_run spec starts after demos");
            let source = self.phase_source(from, before).map_err(|e| RegistryError::InvalidSpec {
                name: spec.name.clone(),
                message: format!("`from_run` = `{from}` cannot feed `{first}`: {e}"),
            })?;
            let status = self.phase(&source.id, before)?.status;
            if status != PhaseStatus::Completed {
                return Err(RegistryError::InvalidSpec {
                    name: spec.name.clone(),
                    message: format!("`from_run` = `{from}` cannot feed `{first}`: its phase `{before}` is {status}, not completed"),
                });
            }
        }
        let now = now_unix_ms();
        let tx = self.immediate()?;
        let id = {
            let next: i64 = self.sql(tx.query_row(
                "SELECT MAX(COALESCE((SELECT seq FROM sqlite_sequence WHERE name = 'runs'), 0), COALESCE((SELECT MAX(seq) FROM runs), 0)) + 1",
                [],
                |r| r.get(0),
            ))?;
            let id = format!("{next:06}-{}", spec.name);
            self.sql(tx.execute(
                "INSERT INTO runs (seq, id, name, status, spec_json, created_unix_ms, updated_unix_ms) VALUES (?1, ?2, ?3, 'queued', ?4, ?5, ?5)",
                params![next, id, spec.name, spec.to_json(), now],
            ))?;
            for (position, phase) in spec.phases.iter().enumerate() {
                self.sql(tx.execute(
                    "INSERT INTO phases (run_id, phase, position, status) VALUES (?1, ?2, ?3, 'pending')",
                    params![id, phase.as_str(), position as i64],
                ))?;
            }
            id
        };
        self.sql(tx.commit())?;
        self.run(&id)
    }

    fn read_run(&self, row: &rusqlite::Row<'_>) -> rusqlite::Result<std::result::Result<RunRecord, RegistryError>> {
        let id: String = row.get(0)?;
        let status: String = row.get(3)?;
        let spec_json: String = row.get(4)?;
        let corrupt = |message: String| RegistryError::Corrupt { path: self.path.clone(), run_id: id.clone(), message };
        let status = match status.parse::<RunStatus>() {
            Ok(s) => s,
            Err(e) => return Ok(Err(corrupt(e))),
        };
        // Not re-validated: a spec accepted by an older build stays readable.
        let spec: RunSpec = match serde_json::from_str(&spec_json) {
            Ok(s) => s,
            Err(e) => return Ok(Err(corrupt(format!("spec_json: {e}")))),
        };
        Ok(Ok(RunRecord {
            id: id.clone(),
            seq: row.get(1)?,
            name: row.get(2)?,
            status,
            spec,
            created_unix_ms: row.get(5)?,
            updated_unix_ms: row.get(6)?,
            heartbeat_unix_ms: row.get(7)?,
            owner: row.get(8)?,
            attempts: row.get(9)?,
            error: row.get(10)?,
        }))
    }

    fn query_runs(&self, where_sql: &str, params: impl rusqlite::Params) -> Result<Vec<RunRecord>> {
        let sql = format!("SELECT {RUN_COLUMNS} FROM runs {where_sql} ORDER BY seq");
        let mut stmt = self.sql(self.conn.prepare_cached(&sql))?;
        let rows = self.sql(stmt.query_map(params, |row| self.read_run(row)))?;
        let mut out = Vec::new();
        for row in rows {
            out.push(self.sql(row)??);
        }
        Ok(out)
    }

    /// One run by id.
    pub fn run(&self, id: &str) -> Result<RunRecord> {
        self.query_runs("WHERE id = ?1", [id])?.pop().ok_or_else(|| RegistryError::UnknownRun(id.into()))
    }

    /// The run that holds `phase` for run `id`: `id` itself when its spec includes the phase,
    /// else the nearest run up its `from_run` chain that does. Where a phase's artifacts are.
    pub fn phase_source(&self, id: &str, phase: Phase) -> Result<RunRecord> {
        let mut run = self.run(id)?;
        let mut seen = vec![run.id.clone()];
        loop {
            if run.spec.runs(phase) {
                return Ok(run);
            }
            let Some(from) = run.spec.from_run.clone() else {
                let phases: Vec<&str> = run.spec.phases.iter().map(|p| p.as_str()).collect();
                return Err(RegistryError::PhaseNotInRun { run_id: run.id.clone(), phase, phases: phases.join(", ") });
            };
            if seen.contains(&from) {
                return Err(RegistryError::Corrupt { path: self.path.clone(), run_id: from, message: "`from_run` chain loops".into() });
            }
            seen.push(from.clone());
            run = self.run(&from)?;
        }
    }

    /// Every run, oldest first.
    pub fn list_runs(&self) -> Result<Vec<RunRecord>> {
        self.query_runs("", [])
    }

    /// Runs in any of `statuses`, oldest first.
    pub fn runs_with_status(&self, statuses: &[RunStatus]) -> Result<Vec<RunRecord>> {
        let all = self.list_runs()?;
        Ok(all.into_iter().filter(|r| statuses.contains(&r.status)).collect())
    }

    /// Runs left `running` or `stopping` whose owner has not sent a heartbeat for
    /// `silent_for` (all such runs with `Duration::ZERO`, what a learner restarting after a
    /// crash asks for): the runs to resume.
    pub fn stale_runs(&self, silent_for: Duration) -> Result<Vec<RunRecord>> {
        let cutoff = now_unix_ms() - silent_for.as_millis() as i64;
        self.query_runs(
            "WHERE status IN ('running', 'stopping') AND COALESCE(heartbeat_unix_ms, updated_unix_ms) <= ?1",
            [cutoff],
        )
    }

    fn status_in(&self, tx: &Transaction<'_>, id: &str) -> Result<RunStatus> {
        let s: Option<String> = self.sql(tx.query_row("SELECT status FROM runs WHERE id = ?1", [id], |r| r.get(0)).optional())?;
        let s = s.ok_or_else(|| RegistryError::UnknownRun(id.into()))?;
        s.parse().map_err(|message| RegistryError::Corrupt { path: self.path.clone(), run_id: id.into(), message })
    }

    /// Moves a run to `to` if the transition is allowed ([`RunStatus::can_become`]); `error`
    /// is recorded with it (kept when `None`). `completed` needs every phase completed.
    pub fn set_run_status(&self, id: &str, to: RunStatus, error: Option<&str>) -> Result<RunRecord> {
        let tx = self.immediate()?;
        let from = self.status_in(&tx, id)?;
        if !from.can_become(to) {
            return Err(RegistryError::RunTransition { run_id: id.into(), from, to });
        }
        if to == RunStatus::Completed {
            for p in self.phases_in(&tx, id)? {
                if p.1 != PhaseStatus::Completed {
                    return Err(RegistryError::Incomplete { run_id: id.into(), phase: p.0, status: p.1 });
                }
            }
        }
        self.sql(tx.execute(
            "UPDATE runs SET status = ?2, updated_unix_ms = ?3, error = COALESCE(?4, error) WHERE id = ?1",
            params![id, to.as_str(), now_unix_ms(), error],
        ))?;
        self.sql(tx.commit())?;
        self.run(id)
    }

    /// A learner takes a run: `queued -> running`, or resumes one left `running` or
    /// `stopping` by a crashed owner (status kept). Counts the attempt and sets the heartbeat.
    pub fn claim_run(&self, id: &str, owner: &str) -> Result<RunRecord> {
        let tx = self.immediate()?;
        let from = self.status_in(&tx, id)?;
        let to = match from {
            RunStatus::Queued => RunStatus::Running,
            s if s.is_active() => s,
            s => return Err(RegistryError::RunTransition { run_id: id.into(), from: s, to: RunStatus::Running }),
        };
        let now = now_unix_ms();
        self.sql(tx.execute(
            // A resumed run's reason for its pause is history now.
            "UPDATE runs SET status = ?2, owner = ?3, attempts = attempts + 1, heartbeat_unix_ms = ?4, updated_unix_ms = ?4, error = NULL WHERE id = ?1",
            params![id, to.as_str(), owner, now],
        ))?;
        self.sql(tx.commit())?;
        self.run(id)
    }

    /// The owner is alive.
    pub fn heartbeat(&self, id: &str) -> Result<()> {
        let n = self.sql(self.conn.execute("UPDATE runs SET heartbeat_unix_ms = ?2 WHERE id = ?1", params![id, now_unix_ms()]))?;
        if n == 0 {
            return Err(RegistryError::UnknownRun(id.into()));
        }
        Ok(())
    }

    fn phases_in(&self, tx: &Transaction<'_>, id: &str) -> Result<Vec<(Phase, PhaseStatus)>> {
        let mut stmt = self.sql(tx.prepare_cached("SELECT phase, status FROM phases WHERE run_id = ?1 ORDER BY position"))?;
        let rows = self.sql(stmt.query_map([id], |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?))))?;
        let mut out = Vec::new();
        for row in rows {
            let (p, s) = self.sql(row)?;
            let corrupt = |message: String| RegistryError::Corrupt { path: self.path.clone(), run_id: id.into(), message };
            out.push((p.parse().map_err(corrupt)?, s.parse().map_err(corrupt)?));
        }
        Ok(out)
    }

    /// Every phase of a run, in order, with its artifacts.
    pub fn phases(&self, id: &str) -> Result<Vec<PhaseRecord>> {
        self.run(id)?;
        let mut stmt = self.sql(self.conn.prepare_cached(
            "SELECT phase, status, started_unix_ms, finished_unix_ms, attempts, metrics_json, error FROM phases WHERE run_id = ?1 ORDER BY position",
        ))?;
        type Row = (String, String, Option<i64>, Option<i64>, u32, Option<String>, Option<String>);
        let rows = self.sql(stmt.query_map([id], |r| -> rusqlite::Result<Row> {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?, r.get(6)?))
        }))?;
        let artifacts = self.artifacts(id)?;
        let mut out = Vec::new();
        for row in rows {
            let (phase, status, started, finished, attempts, metrics, error) = self.sql(row)?;
            let corrupt = |message: String| RegistryError::Corrupt { path: self.path.clone(), run_id: id.into(), message };
            let phase: Phase = phase.parse().map_err(corrupt)?;
            let metrics = match metrics {
                Some(m) => Some(serde_json::from_str(&m).map_err(|e| corrupt(format!("metrics of `{phase}`: {e}")))?),
                None => None,
            };
            out.push(PhaseRecord {
                run_id: id.into(),
                phase,
                status: status.parse().map_err(corrupt)?,
                started_unix_ms: started,
                finished_unix_ms: finished,
                attempts,
                metrics,
                error,
                artifacts: artifacts.iter().filter(|a| a.phase == Some(phase)).cloned().collect(),
            });
        }
        Ok(out)
    }

    /// One phase of a run.
    pub fn phase(&self, id: &str, phase: Phase) -> Result<PhaseRecord> {
        let all = self.phases(id)?;
        let names: Vec<&str> = all.iter().map(|p| p.phase.as_str()).collect();
        let phases = names.join(", ");
        all.into_iter().find(|p| p.phase == phase).ok_or(RegistryError::PhaseNotInRun { run_id: id.into(), phase, phases })
    }

    /// Moves a phase, checking the run's state, the transition and (to start) the order.
    fn move_phase(&self, id: &str, phase: Phase, to: PhaseStatus, metrics: Option<&serde_json::Value>, error: Option<&str>) -> Result<PhaseRecord> {
        let tx = self.immediate()?;
        let run_status = self.status_in(&tx, id)?;
        if !run_status.is_active() {
            return Err(RegistryError::RunNotActive { run_id: id.into(), status: run_status });
        }
        let phases = self.phases_in(&tx, id)?;
        let Some(pos) = phases.iter().position(|p| p.0 == phase) else {
            let names: Vec<&str> = phases.iter().map(|p| p.0.as_str()).collect();
            return Err(RegistryError::PhaseNotInRun { run_id: id.into(), phase, phases: names.join(", ") });
        };
        let from = phases[pos].1;
        if !from.can_become(to) {
            return Err(RegistryError::PhaseTransition { run_id: id.into(), phase, from, to });
        }
        let now = now_unix_ms();
        if to == PhaseStatus::Running {
            if let Some(&(before, status)) = phases[..pos].iter().find(|p| p.1 != PhaseStatus::Completed) {
                return Err(RegistryError::PhaseOrder { run_id: id.into(), phase, before, status });
            }
            self.sql(tx.execute(
                "UPDATE phases SET status = 'running', attempts = attempts + 1, started_unix_ms = COALESCE(started_unix_ms, ?3), finished_unix_ms = NULL, error = NULL WHERE run_id = ?1 AND phase = ?2",
                params![id, phase.as_str(), now],
            ))?;
        } else {
            let metrics = metrics.map(|m| m.to_string());
            self.sql(tx.execute(
                "UPDATE phases SET status = ?3, finished_unix_ms = ?4, metrics_json = COALESCE(?5, metrics_json), error = ?6 WHERE run_id = ?1 AND phase = ?2",
                params![id, phase.as_str(), to.as_str(), now, metrics, error],
            ))?;
        }
        self.sql(tx.execute("UPDATE runs SET updated_unix_ms = ?2, heartbeat_unix_ms = ?2 WHERE id = ?1", params![id, now]))?;
        self.sql(tx.commit())?;
        self.phase(id, phase)
    }

    /// Starts (or, after a crash, resumes) a phase; every earlier phase of the run must be
    /// completed and the run running.
    pub fn start_phase(&self, id: &str, phase: Phase) -> Result<PhaseRecord> {
        self.move_phase(id, phase, PhaseStatus::Running, None, None)
    }

    /// Completes a running phase with its metrics summary. A phase completes once.
    pub fn complete_phase(&self, id: &str, phase: Phase, metrics: &serde_json::Value) -> Result<PhaseRecord> {
        self.move_phase(id, phase, PhaseStatus::Completed, Some(metrics), None)
    }

    pub fn fail_phase(&self, id: &str, phase: Phase, error: &str) -> Result<PhaseRecord> {
        self.move_phase(id, phase, PhaseStatus::Failed, None, Some(error))
    }

    /// A graceful stop reached a checkpoint inside the phase.
    pub fn stop_phase(&self, id: &str, phase: Phase, metrics: Option<&serde_json::Value>) -> Result<PhaseRecord> {
        self.move_phase(id, phase, PhaseStatus::Stopped, metrics, None)
    }

    /// Records a committed artifact (after the store's manifest names it). Recording the same
    /// entry again is a no-op; a different SHA-256 under the same name is refused.
    pub fn record_artifact(&self, id: &str, phase: Option<Phase>, entry: &ArtifactEntry) -> Result<()> {
        let tx = self.immediate()?;
        self.status_in(&tx, id)?;
        let recorded: Option<String> = self.sql(
            tx.query_row("SELECT sha256 FROM artifacts WHERE run_id = ?1 AND name = ?2", params![id, entry.name], |r| r.get(0)).optional(),
        )?;
        match recorded {
            Some(sha) if sha == entry.sha256 => return Ok(()),
            Some(recorded) => return Err(RegistryError::ArtifactRecorded { run_id: id.into(), name: entry.name.clone(), recorded }),
            None => {}
        }
        self.sql(tx.execute(
            "INSERT INTO artifacts (run_id, name, phase, sha256, bytes, written_unix_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![id, entry.name, phase.map(|p| p.as_str()), entry.sha256, entry.bytes as i64, entry.written_unix_ms],
        ))?;
        self.sql(tx.commit())
    }

    /// Forgets an artifact the store set aside as damaged (its file is kept, renamed).
    pub fn forget_artifact(&self, id: &str, name: &str) -> Result<()> {
        let tx = self.immediate()?;
        self.status_in(&tx, id)?;
        self.sql(tx.execute("DELETE FROM artifacts WHERE run_id = ?1 AND name = ?2", params![id, name]))?;
        self.sql(tx.commit())
    }

    /// Every artifact recorded for a run, by name.
    pub fn artifacts(&self, id: &str) -> Result<Vec<ArtifactRecord>> {
        let mut stmt = self.sql(
            self.conn.prepare_cached("SELECT name, phase, sha256, bytes, written_unix_ms FROM artifacts WHERE run_id = ?1 ORDER BY name"),
        )?;
        type Row = (String, Option<String>, String, i64, i64);
        let rows = self.sql(stmt.query_map([id], |r| -> rusqlite::Result<Row> { Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?)) }))?;
        let mut out = Vec::new();
        for row in rows {
            let (name, phase, sha256, bytes, written_unix_ms) = self.sql(row)?;
            let phase = match phase {
                Some(p) => Some(p.parse().map_err(|message| RegistryError::Corrupt { path: self.path.clone(), run_id: id.into(), message })?),
                None => None,
            };
            out.push(ArtifactRecord { run_id: id.into(), phase, entry: ArtifactEntry { name, sha256, bytes: bytes as u64, written_unix_ms } });
        }
        Ok(out)
    }

    /// One recorded artifact, if any.
    pub fn artifact(&self, id: &str, name: &str) -> Result<Option<ArtifactRecord>> {
        Ok(self.artifacts(id)?.into_iter().find(|a| a.entry.name == name))
    }
}
