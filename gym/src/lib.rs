//! `pnp_gym._core`: the workcell for Python. One [`Cell`] (a `gymnasium.Env` wraps it) and a
//! [`VecCell`] of K workcells stepped together (the Stable-Baselines3 `VecEnv` wraps it), each
//! with the rule-based expert beside it. The Python side (`gym/python/pnp_gym`) holds the
//! gymnasium and SB3 conventions; this side holds the cell and steps it with the GIL released.
//!
//! No libtorch here: `pnp-common` is built without its `torch` feature, so `import torch` works
//! in the same process.

use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pnp_workcell::config::{EpisodeMode, WorkcellConfig};
use pnp_workcell::expert::{Expert, ExpertConfig};
use pnp_workcell::task::{ACT_DIM, EpisodeStart, PnpEnv, ResetOptions, StepInfo, VecEnv, obs, vec_env};
use pnp_workcell::CellError;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The scenario (`smooth`, `worn`, `harsh` or a `.toml` path) with the caller's overrides, checked
/// by the same validation as `pnp eval`'s.
fn cell_config(scenario: &str, layout: Option<&str>, action_mode: Option<&str>, episode_mode: Option<&str>) -> PyResult<WorkcellConfig> {
    let mut cfg = WorkcellConfig::scenario(scenario).map_err(|e| PyValueError::new_err(format!("scenario: {e}")))?;
    if let Some(l) = layout {
        if obs::layout(l).is_none() {
            return Err(PyValueError::new_err(format!(
                "layout: unknown observation layout `{l}` (known: {:?}, each optionally with `:scaled`)",
                obs::LAYOUT_NAMES
            )));
        }
        cfg.task.obs_layout = l.to_string();
    }
    if let Some(m) = action_mode {
        let Some(mode) = pnp_common::runspec::ActionModeName::parse(m) else {
            let known: Vec<_> = pnp_common::runspec::ActionModeName::ALL.iter().map(|m| m.as_str()).collect();
            return Err(PyValueError::new_err(format!("action_mode must be one of {known:?}, got `{m}`")));
        };
        cfg.motion.action_mode = mode.into();
    }
    if let Some(m) = episode_mode {
        cfg.task.episode_mode = match m {
            "terminate_on_success" => EpisodeMode::TerminateOnSuccess,
            "fixed_horizon" => EpisodeMode::FixedHorizon,
            _ => return Err(PyValueError::new_err(format!("episode_mode must be `terminate_on_success` or `fixed_horizon`, got `{m}`"))),
        };
    }
    cfg.validate().map_err(|e| PyValueError::new_err(format!("workcell config: {e}")))?;
    Ok(cfg)
}

/// `expert` (blind), `expert-sensing` or `expert-vision`, as `pnp eval --policy` names them.
fn expert_config(name: &str) -> PyResult<ExpertConfig> {
    match name {
        "expert" => Ok(ExpertConfig::default()),
        "expert-sensing" | "expert-vision" => Ok(ExpertConfig::sensing(name == "expert-vision")),
        _ => Err(PyValueError::new_err(format!("expert must be `expert`, `expert-sensing` or `expert-vision`, got `{name}`"))),
    }
}

fn cell_error(e: CellError) -> PyErr {
    match e {
        CellError::BadAction(_) | CellError::BadReset(_) | CellError::Config(_) => PyValueError::new_err(e.to_string()),
        _ => PyRuntimeError::new_err(e.to_string()),
    }
}

/// The step's info as gymnasium users read it: the task's progress, the success signal SB3's
/// `Monitor` and `EvalCallback` look for (`is_success`: seated), contact and safety.
fn info_dict<'py>(py: Python<'py>, i: &StepInfo) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("stage", i.stage)?;
    d.set_item("picked", i.picked)?;
    d.set_item("placed", i.placed)?;
    d.set_item("seated", i.seated)?;
    d.set_item("is_success", i.seated == Some(true))?;
    d.set_item("episode_steps", i.episode_steps)?;
    d.set_item("active_pallet", i.active)?;
    d.set_item("contact_force_n", i.contact_force_n)?;
    d.set_item("gripper_force_n", i.gripper_force_n)?;
    d.set_item("safety_violations", i.safety_violations)?;
    d.set_item("grip_failures", i.grip_failures)?;
    d.set_item("reward_progress", i.reward.progress)?;
    d.set_item("reward_contact", i.reward.contact)?;
    d.set_item("reward_bonus", i.reward.bonus)?;
    Ok(d)
}

fn check_len(what: &str, got: usize, want: usize) -> PyResult<()> {
    if got != want {
        return Err(PyValueError::new_err(format!("{what} has {got} values, expected {want}")));
    }
    Ok(())
}

/// One workcell.
#[pyclass(module = "pnp_gym._core")]
struct Cell {
    env: PnpEnv,
    expert: Expert,
    obs: Vec<f32>,
    reset_once: bool,
}

#[pymethods]
impl Cell {
    #[new]
    #[pyo3(signature = (scenario = "worn", layout = None, action_mode = None, episode_mode = None, expert = "expert"))]
    fn new(scenario: &str, layout: Option<&str>, action_mode: Option<&str>, episode_mode: Option<&str>, expert: &str) -> PyResult<Self> {
        let cfg = cell_config(scenario, layout, action_mode, episode_mode)?;
        let expert = Expert::new(expert_config(expert)?);
        let env = PnpEnv::new(cfg).map_err(cell_error)?;
        let obs = vec![0.0; env.obs_dim()];
        Ok(Self { env, expert, obs, reset_once: false })
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.env.obs_dim()
    }
    #[getter]
    fn act_dim(&self) -> usize {
        ACT_DIM
    }
    #[getter]
    fn layout(&self) -> String {
        self.env.obs_layout().name.clone()
    }
    #[getter]
    fn layout_hash(&self) -> String {
        self.env.obs_layout().hash()
    }
    #[getter]
    fn feature_names(&self) -> Vec<String> {
        self.env.obs_layout().features.clone()
    }
    #[getter]
    fn scenario(&self) -> String {
        self.env.config().scenario.clone()
    }
    #[getter]
    fn horizon(&self) -> u32 {
        self.env.config().timing.horizon_steps
    }
    #[getter]
    fn control_hz(&self) -> f64 {
        let t = &self.env.config().timing;
        t.physics_hz / t.physics_steps_per_env_step as f64
    }

    /// Starts an episode with this seed (from home, or `holding` the pallet above the pick) and
    /// returns its first observation.
    #[pyo3(signature = (seed, start = "home"))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64, start: &str) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let start = match start {
            "home" => EpisodeStart::Home,
            "holding" => EpisodeStart::Holding,
            _ => return Err(PyValueError::new_err(format!("start must be `home` or `holding`, got `{start}`"))),
        };
        let (env, expert, obs) = (&mut self.env, &mut self.expert, &mut self.obs);
        py.detach(|| {
            env.reset(seed, ResetOptions { start, ..Default::default() })?;
            expert.reset(env);
            env.observe(obs);
            Ok::<_, CellError>(())
        })
        .map_err(cell_error)?;
        self.reset_once = true;
        Ok(self.obs.clone().into_pyarray(py))
    }

    /// One control step: `(obs, reward, terminated, truncated, info)`.
    fn step<'py>(&mut self, py: Python<'py>, action: PyReadonlyArray1<'py, f32>) -> PyResult<(Bound<'py, PyArray1<f32>>, f64, bool, bool, Bound<'py, PyDict>)> {
        if !self.reset_once {
            return Err(PyRuntimeError::new_err("step before the first reset"));
        }
        let a = action.as_slice()?.to_vec();
        check_len("the action", a.len(), ACT_DIM)?;
        let (env, obs) = (&mut self.env, &mut self.obs);
        let out = py.detach(|| env.step(&a, obs)).map_err(cell_error)?;
        Ok((self.obs.clone().into_pyarray(py), out.reward, out.terminated, out.truncated, info_dict(py, &out.info)?))
    }

    /// The expert's normalised action for the cell's current state (its state machine advances:
    /// call it once per step).
    fn expert_action<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f32>>> {
        if !self.reset_once {
            return Err(PyRuntimeError::new_err("the expert acts after the first reset"));
        }
        Ok(self.expert.act(&self.env).to_vec().into_pyarray(py))
    }

    /// The info of the newest step (or of the reset).
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        info_dict(py, self.env.info())
    }
}

/// K workcells stepped together with same-step autoreset (`pnp_common::env::VecEnv`, as the
/// actors step them): episode j of workcell i runs with seed
/// `pnp_common::env::training_seed(seed, i, j)` = `seed + i + 0x9E3779B9 * j`.
#[pyclass(module = "pnp_gym._core")]
struct VecCell {
    envs: VecEnv,
    experts: Vec<Expert>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    infos: Vec<StepInfo>,
    reset_once: bool,
}

#[pymethods]
impl VecCell {
    #[new]
    #[pyo3(signature = (num_envs, scenario = "worn", seed = 0, layout = None, action_mode = None, episode_mode = None, expert = "expert"))]
    fn new(
        num_envs: usize,
        scenario: &str,
        seed: u64,
        layout: Option<&str>,
        action_mode: Option<&str>,
        episode_mode: Option<&str>,
        expert: &str,
    ) -> PyResult<Self> {
        let cfg = cell_config(scenario, layout, action_mode, episode_mode)?;
        let ecfg = expert_config(expert)?;
        let envs = vec_env(&cfg, num_envs, EpisodeStart::Home, seed).map_err(cell_error)?;
        let k = envs.len();
        Ok(Self {
            envs,
            experts: (0..k).map(|_| Expert::new(ecfg.clone())).collect(),
            rewards: vec![0.0; k],
            terminated: vec![false; k],
            truncated: vec![false; k],
            infos: vec![StepInfo::default(); k],
            reset_once: false,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.envs.obs_dim()
    }

    /// Resets every workcell (with a new base seed, if given) and returns the observations [K, d].
    #[pyo3(signature = (seed = None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let first = seed.unwrap_or(self.envs.first_seed());
        let (envs, experts) = (&mut self.envs, &mut self.experts);
        py.detach(|| {
            envs.reset(first)?;
            for (x, e) in experts.iter_mut().zip(envs.envs()) {
                x.reset(&e.env);
            }
            Ok::<_, CellError>(())
        })
        .map_err(cell_error)?;
        self.reset_once = true;
        self.observations(py)
    }

    /// Steps every workcell with `actions` [K, 5]: `(obs, rewards, terminated, truncated,
    /// final_obs, infos)`. Where an episode ended, `obs` is the next episode's first observation
    /// and `final_obs` the ended one's last (rows elsewhere are stale).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f32>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray2<f32>>,
        Vec<Bound<'py, PyDict>>,
    )> {
        if !self.reset_once {
            return Err(PyRuntimeError::new_err("step before the first reset"));
        }
        let k = self.envs.len();
        let shape = actions.shape();
        if shape != [k, ACT_DIM] {
            return Err(PyValueError::new_err(format!("actions have shape {shape:?}, expected [{k}, {ACT_DIM}]")));
        }
        let a = actions.as_slice()?.to_vec();
        let (envs, experts, rewards, terminated, truncated, infos) =
            (&mut self.envs, &mut self.experts, &mut self.rewards, &mut self.terminated, &mut self.truncated, &mut self.infos);
        py.detach(|| {
            let steps = envs.step(&a)?;
            for (i, s) in steps.iter().enumerate() {
                (rewards[i], terminated[i], truncated[i], infos[i]) = (s.reward, s.end.terminated(), s.end.truncated(), s.info);
                if s.end.is_over() {
                    experts[i].reset(&envs.envs()[i].env);
                }
            }
            Ok::<_, CellError>(())
        })
        .map_err(cell_error)?;
        let d = self.envs.obs_dim();
        let infos = self.infos.iter().map(|i| info_dict(py, i)).collect::<PyResult<Vec<_>>>()?;
        let final_obs = self.envs.final_obs().to_vec().into_pyarray(py).reshape([k, d])?;
        Ok((
            self.observations(py)?,
            self.rewards.clone().into_pyarray(py),
            self.terminated.clone().into_pyarray(py),
            self.truncated.clone().into_pyarray(py),
            final_obs,
            infos,
        ))
    }

    /// The experts' actions [K, 5] for the workcells' current states (each state machine
    /// advances: call it once per step).
    fn expert_actions<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        if !self.reset_once {
            return Err(PyRuntimeError::new_err("the experts act after the first reset"));
        }
        let k = self.envs.len();
        let mut out = Vec::with_capacity(k * ACT_DIM);
        for (x, e) in self.experts.iter_mut().zip(self.envs.envs()) {
            out.extend_from_slice(&x.act(&e.env));
        }
        out.into_pyarray(py).reshape([k, ACT_DIM])
    }
}

impl VecCell {
    fn observations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        self.envs.obs().to_vec().into_pyarray(py).reshape([self.envs.len(), self.envs.obs_dim()])
    }
}

/// The observation layouts by name, each as its feature names.
#[pyfunction]
fn layouts() -> Vec<(String, Vec<String>)> {
    obs::LAYOUT_NAMES
        .iter()
        .filter_map(|n| obs::layout(n))
        .map(|l| (l.name.clone(), l.features.clone()))
        .collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Cell>()?;
    m.add_class::<VecCell>()?;
    m.add_function(wrap_pyfunction!(layouts, m)?)?;
    m.add("ACT_DIM", ACT_DIM)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
