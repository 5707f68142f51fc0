//! `hbrl._core`: the thin PyO3 binding of `hbrl-core`. No numerics here: arrays are checked
//! (shape, C order) and handed to the core with the GIL released; errors become Python exceptions
//! in one place (`errors.rs`: `ValueError` for bad input, `RuntimeError` for numerical failures).

mod errors;

use hbrl_core::{
    Belief as CoreBelief, BeliefParams, Grid, GridRef, Likelihood, PathMiFields, PathMiParams,
    ServiceParams, Solver,
};
use numpy::ndarray::Array2;
use numpy::{
    Element, IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2,
    PyReadwriteArray1, PyReadwriteArray2, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use errors::{arg_err, count, BindResult, CoreErr};

/// The values of a `(gy, gx)` C-contiguous array.
fn grid_slice<'a, T: Element>(
    name: &str,
    a: &'a PyReadonlyArray2<'_, T>,
    gy: usize,
    gx: usize,
) -> BindResult<&'a [T]> {
    let shape = a.shape();
    if shape != [gy, gx] {
        return Err(arg_err(
            name,
            format!(
                "expected shape ({gy}, {gx}), got ({}, {})",
                shape[0], shape[1]
            ),
        ));
    }
    contiguous(name, a)
}

fn contiguous<'a, T: Element>(name: &str, a: &'a PyReadonlyArray2<'_, T>) -> BindResult<&'a [T]> {
    a.as_slice().map_err(|_| {
        arg_err(
            name,
            "must be a C-contiguous array (use numpy.ascontiguousarray)",
        )
    })
}

/// Rows of an `(N, C)` float64 array as fixed-size arrays.
fn rows<const C: usize>(
    name: &str,
    a: &PyReadonlyArray2<'_, f64>,
    n: Option<usize>,
) -> BindResult<Vec<[f64; C]>> {
    let shape = a.shape();
    let ok = shape[1] == C && n.is_none_or(|n| shape[0] == n);
    if !ok {
        let want = n.map_or("N".to_owned(), |n| n.to_string());
        return Err(arg_err(
            name,
            format!(
                "expected shape ({want}, {C}), got ({}, {})",
                shape[0], shape[1]
            ),
        ));
    }
    let flat = contiguous(name, a)?;
    Ok(flat
        .chunks_exact(C)
        .map(|c| {
            let mut row = [0.0; C];
            row.copy_from_slice(c);
            row
        })
        .collect())
}

/// A new `(gy, gx)` float64 array.
type GridArray<'py> = Bound<'py, PyArray2<f64>>;

fn to_grid_array<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    gy: usize,
    gx: usize,
) -> BindResult<Bound<'py, PyArray2<f64>>> {
    Array2::from_shape_vec((gy, gx), v)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| arg_err("output", e))
}

/// The LGCP belief over a `(Gy, Gx)` grid (see `hbrl._core.pyi`).
#[pyclass(module = "hbrl._core", name = "Belief")]
struct Belief {
    inner: CoreBelief,
}

/// The belief's parameters, read by name from a `hbrl.belief.BeliefParams` (or any object with
/// these attributes); validated by the core's `BeliefParams::validate`.
#[derive(FromPyObject)]
struct ParamsArg {
    #[pyo3(attribute)]
    tau: f64,
    #[pyo3(attribute)]
    beta: f64,
    #[pyo3(attribute)]
    n_newton: i64,
    #[pyo3(attribute)]
    n_pcg: i64,
    #[pyo3(attribute)]
    gamma_v: f64,
    #[pyo3(attribute)]
    sigma2_min: f64,
    #[pyo3(attribute)]
    sigma2_max: f64,
    #[pyo3(attribute)]
    likelihood: String,
    #[pyo3(attribute)]
    solver: String,
    #[pyo3(attribute)]
    pcg_tol: f64,
    #[pyo3(attribute)]
    pcg_max_iter: i64,
}

impl ParamsArg {
    fn to_core(&self) -> BindResult<BeliefParams> {
        Ok(BeliefParams {
            tau: self.tau,
            beta: self.beta,
            n_newton: count("n_newton", self.n_newton)?,
            n_pcg: count("n_pcg", self.n_pcg)?,
            gamma_v: self.gamma_v,
            sigma2_min: self.sigma2_min,
            sigma2_max: self.sigma2_max,
            likelihood: self.likelihood.parse::<Likelihood>()?,
            solver: Solver::from_name(
                &self.solver,
                self.pcg_tol,
                count("pcg_max_iter", self.pcg_max_iter)?,
            )?,
        })
    }
}

#[pymethods]
impl Belief {
    #[new]
    fn new(mask: PyReadonlyArray2<'_, bool>, params: ParamsArg) -> BindResult<Self> {
        let shape = mask.shape();
        let (gy, gx) = (shape[0], shape[1]);
        let m = contiguous("mask", &mask)?;
        let grid = Grid::from_mask(gy, gx, m)?;
        let inner = CoreBelief::new(grid, params.to_core()?)?;
        Ok(Self { inner })
    }

    /// One belief step; returns new arrays `(var_pred, var_post)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        y: PyReadonlyArray2<'py, f64>,
        exposure: PyReadonlyArray2<'py, bool>,
    ) -> BindResult<(GridArray<'py>, GridArray<'py>)> {
        let (gy, gx) = self.inner.shape();
        let ys = grid_slice("y", &y, gy, gx)?;
        let es = grid_slice("exposure", &exposure, gy, gx)?;
        let inner = &mut self.inner;
        let (var_pred, var_post) = py.detach(|| {
            let mut var_pred = vec![0.0; gy * gx];
            let mut var_post = vec![0.0; gy * gx];
            inner
                .step(ys, es, &mut var_pred, &mut var_post)
                .map(|()| (var_pred, var_post))
        })?;
        Ok((
            to_grid_array(py, var_pred, gy, gx)?,
            to_grid_array(py, var_post, gy, gx)?,
        ))
    }

    /// Back to the prior.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Restores a whole state (full-grid arrays; values outside G are ignored).
    #[allow(clippy::too_many_arguments)]
    fn set_state(
        &mut self,
        u: PyReadonlyArray2<'_, f64>,
        var: PyReadonlyArray2<'_, f64>,
        visits: PyReadonlyArray2<'_, f64>,
        staleness: PyReadonlyArray2<'_, f64>,
        counts: PyReadonlyArray2<'_, f64>,
        exposure: PyReadonlyArray2<'_, f64>,
    ) -> BindResult<()> {
        let (gy, gx) = self.inner.shape();
        Ok(self.inner.set_state(
            grid_slice("u", &u, gy, gx)?,
            grid_slice("var", &var, gy, gx)?,
            grid_slice("visits", &visits, gy, gx)?,
            grid_slice("staleness", &staleness, gy, gx)?,
            grid_slice("counts", &counts, gy, gx)?,
            grid_slice("exposure", &exposure, gy, gx)?,
        )?)
    }

    /// `(mean exp(u), mean var, mean visits)` over G.
    fn summary(&self) -> (f64, f64, f64) {
        self.inner.summary()
    }

    /// Log posterior (up to a constant) at the current u.
    fn log_posterior(
        &self,
        y: PyReadonlyArray2<'_, f64>,
        exposure: PyReadonlyArray2<'_, bool>,
    ) -> BindResult<f64> {
        let (gy, gx) = self.inner.shape();
        let ys = grid_slice("y", &y, gy, gx)?;
        let es = grid_slice("exposure", &exposure, gy, gx)?;
        Ok(self.inner.log_posterior(ys, es)?)
    }

    #[getter]
    fn u<'py>(&self, py: Python<'py>) -> BindResult<Bound<'py, PyArray2<f64>>> {
        let (gy, gx) = self.inner.shape();
        to_grid_array(py, self.inner.u(), gy, gx)
    }

    #[getter]
    fn var<'py>(&self, py: Python<'py>) -> BindResult<Bound<'py, PyArray2<f64>>> {
        let (gy, gx) = self.inner.shape();
        to_grid_array(py, self.inner.var(), gy, gx)
    }

    #[getter]
    fn visits<'py>(&self, py: Python<'py>) -> BindResult<Bound<'py, PyArray2<f64>>> {
        let (gy, gx) = self.inner.shape();
        to_grid_array(py, self.inner.visits(), gy, gx)
    }

    #[getter]
    fn staleness<'py>(&self, py: Python<'py>) -> BindResult<Bound<'py, PyArray2<f64>>> {
        let (gy, gx) = self.inner.shape();
        to_grid_array(py, self.inner.staleness(), gy, gx)
    }

    #[getter]
    fn counts<'py>(&self, py: Python<'py>) -> BindResult<Bound<'py, PyArray2<f64>>> {
        let (gy, gx) = self.inner.shape();
        to_grid_array(py, self.inner.counts(), gy, gx)
    }

    #[getter]
    fn exposure<'py>(&self, py: Python<'py>) -> BindResult<Bound<'py, PyArray2<f64>>> {
        let (gy, gx) = self.inner.shape();
        to_grid_array(py, self.inner.exposure(), gy, gx)
    }

    #[getter]
    fn shape(&self) -> (usize, usize) {
        self.inner.shape()
    }

    #[getter]
    fn n_active(&self) -> usize {
        self.inner.n_active()
    }

    fn __repr__(&self) -> String {
        let (gy, gx) = self.inner.shape();
        let p = self.inner.params();
        format!(
            "Belief(shape=({gy}, {gx}), n_active={}, tau={}, beta={}, likelihood={:?}, solver={:?})",
            self.inner.n_active(),
            p.tau,
            p.beta,
            p.likelihood,
            p.solver
        )
    }
}

/// The PathMI parameters, read by name from a `hbrl.pathmi.PathMIParams` (or any object with these
/// attributes): `delta`, `r_c`, `d_max`, `L`, `omega_s`, `s_max` and `service`, None for the
/// paper's PathMI or an object with `weight`, `w1`, `n_s`, `pi_req` and `hover` for the
/// service-aware planner. Validated by the core.
#[derive(FromPyObject)]
struct PathMiArg {
    #[pyo3(attribute)]
    delta: f64,
    #[pyo3(attribute)]
    r_c: f64,
    #[pyo3(attribute)]
    d_max: f64,
    #[pyo3(attribute("L"))]
    l: i64,
    #[pyo3(attribute)]
    omega_s: f64,
    #[pyo3(attribute)]
    s_max: f64,
    #[pyo3(attribute)]
    service: Option<ServiceArg>,
}

/// The service-aware part of `PathMiArg`.
#[derive(FromPyObject, Clone, Copy)]
struct ServiceArg {
    #[pyo3(attribute)]
    weight: f64,
    #[pyo3(attribute)]
    w1: f64,
    #[pyo3(attribute)]
    n_s: f64,
    #[pyo3(attribute)]
    pi_req: f64,
    #[pyo3(attribute)]
    hover: bool,
}

impl PathMiArg {
    fn core(&self) -> BindResult<(PathMiParams, Option<ServiceParams>)> {
        let params = PathMiParams {
            r_c: self.r_c,
            d_max: self.d_max,
            l: count("L", self.l)?,
            omega_s: self.omega_s,
            s_max: self.s_max,
        };
        let service = self.service.map(|s| ServiceParams {
            service_weight: s.weight,
            w1: s.w1,
            n_s: s.n_s,
            pi_req: s.pi_req,
            hover: s.hover,
        });
        Ok((params, service))
    }
}

/// PathMI in one call: the scores of every agent's candidate paths, `(N, 8)` (`(N, 9)` for the
/// service-aware planner with `hover`, the hover candidate last), or with `actions` each agent's
/// action in `[-1, 1]^2` toward the first waypoint of its best path, `(N, 2)`. `u` (the posterior
/// mean of the log-intensity) is required by the service-aware planner and read only by it.
/// Arrays are checked here; the core runs with the GIL released.
#[pyfunction]
#[pyo3(signature = (var, visits, staleness, mask, positions, bounds, params, u=None,
                    actions=false))]
#[allow(clippy::too_many_arguments)]
fn pathmi<'py>(
    py: Python<'py>,
    var: PyReadonlyArray2<'py, f64>,
    visits: PyReadonlyArray2<'py, f64>,
    staleness: PyReadonlyArray2<'py, f64>,
    mask: PyReadonlyArray2<'py, bool>,
    positions: PyReadonlyArray2<'py, f64>,
    bounds: PyReadonlyArray2<'py, f64>,
    params: PathMiArg,
    u: Option<PyReadonlyArray2<'py, f64>>,
    actions: bool,
) -> BindResult<Bound<'py, PyArray2<f64>>> {
    let shape = mask.shape();
    let (gy, gx) = (shape[0], shape[1]);
    let (prm, service) = params.core()?;
    let pos = rows::<2>("positions", &positions, None)?;
    let bnd = rows::<4>("bounds", &bounds, Some(pos.len()))?;
    let m = contiguous("mask", &mask)?;
    let fields = PathMiFields {
        var: grid_slice("var", &var, gy, gx)?,
        visits: grid_slice("visits", &visits, gy, gx)?,
        staleness: grid_slice("staleness", &staleness, gy, gx)?,
    };
    let svc = match service {
        Some(sp) => {
            let u = u.as_ref().ok_or_else(|| {
                arg_err("u", "the service-aware planner needs the posterior mean u")
            })?;
            Some((grid_slice("u", u, gy, gx)?, sp))
        }
        None => None,
    };
    let n = pos.len();
    let delta = params.delta;
    let (flat, cols) = py.detach(|| {
        let grid = GridRef::new(gy, gx, delta, m)?;
        hbrl_core::Result::Ok(match (actions, svc) {
            (false, None) => (
                hbrl_core::pathmi_scores(&grid, &fields, &pos, &bnd, &prm)?,
                hbrl_core::pathmi::N_DIRECTIONS,
            ),
            (true, None) => {
                let acts = hbrl_core::pathmi_actions(&grid, &fields, &pos, &bnd, &prm)?;
                (acts.into_iter().flatten().collect(), 2)
            }
            (false, Some((u, sp))) => (
                hbrl_core::pathmi_service_scores(&grid, &fields, u, &pos, &bnd, &prm, &sp)?,
                sp.directions().len(),
            ),
            (true, Some((u, sp))) => {
                let acts =
                    hbrl_core::pathmi_service_actions(&grid, &fields, u, &pos, &bnd, &prm, &sp)?;
                (acts.into_iter().flatten().collect(), 2)
            }
        })
    })?;
    to_grid_array(py, flat, n, cols)
}

/// Per agent, the flat indices (ascending, int64) of the cells of G within `r_c` of it.
#[pyfunction]
#[pyo3(signature = (mask, positions, delta, r_c))]
fn footprint_cells<'py>(
    py: Python<'py>,
    mask: PyReadonlyArray2<'py, bool>,
    positions: PyReadonlyArray2<'py, f64>,
    delta: f64,
    r_c: f64,
) -> BindResult<Vec<Bound<'py, PyArray1<i64>>>> {
    let shape = mask.shape();
    let (gy, gx) = (shape[0], shape[1]);
    let m = contiguous("mask", &mask)?;
    let pos = rows::<2>("positions", &positions, None)?;
    let cells = py.detach(|| {
        let grid = GridRef::new(gy, gx, delta, m)?;
        hbrl_core::footprint_cells(&grid, &pos, r_c)
    })?;
    Ok(cells
        .into_iter()
        .map(|c| {
            let v: Vec<i64> = c.into_iter().map(|k| k as i64).collect();
            PyArray1::from_vec(py, v)
        })
        .collect())
}

/// What `EnvStep.step` returns (see `hbrl._core.pyi`).
type EnvStepOut<'py> = (
    Bound<'py, PyArray2<f64>>,
    Vec<Bound<'py, PyArray1<i64>>>,
    Bound<'py, PyArray1<i64>>,
    (
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<i64>>,
    ),
    (f64, f64, f64, f64),
    usize,
    Vec<usize>,
    usize,
    (f64, f64, f64),
);

/// The sensing counts returned by the caller's `draw`: a 1-D int64 or float64 array.
fn drawn_counts(drawn: &Bound<'_, PyAny>) -> BindResult<Vec<f64>> {
    if let Ok(a) = drawn.extract::<PyReadonlyArray1<'_, f64>>() {
        return Ok(a.as_array().iter().copied().collect());
    }
    if let Ok(a) = drawn.extract::<PyReadonlyArray1<'_, i64>>() {
        return Ok(a.as_array().iter().map(|&v| v as f64).collect());
    }
    Err(arg_err("draw", "must return a 1-D int64 or float64 array"))
}

/// The whole env step around a `Belief`, in one call (see `hbrl._core.pyi`).
#[pyclass(module = "hbrl._core", name = "EnvStep")]
struct EnvStep {
    inner: hbrl_core::EnvStep,
}

#[pymethods]
impl EnvStep {
    #[new]
    #[pyo3(signature = (mask, delta, lo, hi, regions, d_max, r_c, delta_t, overlap_penalty))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        mask: PyReadonlyArray2<'_, bool>,
        delta: f64,
        lo: PyReadonlyArray2<'_, f64>,
        hi: PyReadonlyArray2<'_, f64>,
        regions: PyReadonlyArray2<'_, bool>,
        d_max: f64,
        r_c: f64,
        delta_t: f64,
        overlap_penalty: &str,
    ) -> BindResult<Self> {
        let shape = mask.shape();
        let grid = Grid::new(shape[0], shape[1], delta, contiguous("mask", &mask)?)?;
        let lo = rows::<2>("lo", &lo, None)?;
        let hi = rows::<2>("hi", &hi, Some(lo.len()))?;
        let regions = grid_slice("regions", &regions, lo.len(), grid.n_cells())?;
        let params = hbrl_core::StepParams {
            d_max,
            r_c,
            delta_t,
            overlap: overlap_penalty.parse()?,
        };
        let inner = hbrl_core::EnvStep::new(grid, &lo, &hi, regions, params)?;
        Ok(Self { inner })
    }

    /// One env step: part 1 (GIL released), `draw(covered)`, part 2 (GIL released).
    #[allow(clippy::too_many_arguments)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        belief: &Bound<'py, Belief>,
        positions: PyReadonlyArray2<'py, f64>,
        action: PyReadonlyArray2<'py, f64>,
        mut visited: PyReadwriteArray2<'py, bool>,
        mut seen: PyReadwriteArray1<'py, bool>,
        draw: &Bound<'py, PyAny>,
    ) -> PyResult<EnvStepOut<'py>> {
        let n = self.inner.n_agents();
        let pos = rows::<2>("positions", &positions, Some(n))?;
        let act = rows::<2>("action", &action, Some(n))?;
        let inner = &mut self.inner;
        py.detach(|| inner.sense(&pos, &act)).map_err(CoreErr)?;
        let covered: Vec<i64> = inner.covered().iter().map(|&k| k as i64).collect();
        let covered = PyArray1::from_vec(py, covered);
        let counts = drawn_counts(&draw.call1((covered.clone(),))?)?;
        let mut b = belief.try_borrow_mut()?;
        let core_belief = &mut b.inner;
        let vis = visited
            .as_slice_mut()
            .map_err(|_| arg_err("visited", "must be a C-contiguous bool array"))?;
        let sn = seen
            .as_slice_mut()
            .map_err(|_| arg_err("seen", "must be a C-contiguous bool array"))?;
        let out = py
            .detach(|| inner.update(core_belief, &counts, vis, sn))
            .map_err(CoreErr)?;
        let flat: Vec<f64> = inner.positions().iter().flatten().copied().collect();
        let new_pos = to_grid_array(py, flat, n, 2)?;
        let fps = inner
            .footprints()
            .iter()
            .map(|fp| PyArray1::from_iter(py, fp.iter().map(|&k| k as i64)))
            .collect();
        let (vp, vq, m) = inner.covered_fields();
        let fields = (
            PyArray1::from_vec(py, counts),
            PyArray1::from_vec(py, vp),
            PyArray1::from_vec(py, vq),
            PyArray1::from_iter(py, m.into_iter().map(i64::from)),
        );
        Ok((
            new_pos,
            fps,
            covered,
            fields,
            (out.service, out.explore, out.overlap, out.travel),
            out.overlap_cells,
            out.fresh,
            out.fresh_any,
            out.summary,
        ))
    }
}

/// Sets the number of threads of the core's pool (`n >= 1`; results do not depend on it).
#[pyfunction]
fn set_num_threads(n: i64) -> BindResult<()> {
    let n = count("n", n)?;
    Ok(hbrl_core::set_num_threads(n)?)
}

/// The number of threads of the core's pool.
#[pyfunction]
fn num_threads() -> usize {
    hbrl_core::num_threads()
}

/// The instruction set the core's hot kernels use: `"avx512"`, `"avx2"`, `"sse2"` or `"scalar"`.
#[pyfunction]
fn simd_level() -> &'static str {
    hbrl_core::simd::level().name()
}

/// The instruction sets this CPU supports, narrowest first.
#[pyfunction]
fn simd_levels() -> Vec<&'static str> {
    hbrl_core::simd::available()
        .into_iter()
        .map(|l| l.name())
        .collect()
}

/// Uses the instruction set `name` from now on (one of `simd_levels()`; results do not depend on
/// it).
#[pyfunction]
fn set_simd_level(name: &str) -> BindResult<()> {
    Ok(hbrl_core::simd::set_level(
        hbrl_core::simd::Level::from_name(name)?,
    )?)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("U_BOUND", hbrl_core::U_BOUND)?;
    m.add_class::<Belief>()?;
    m.add_class::<EnvStep>()?;
    m.add_function(wrap_pyfunction!(pathmi, m)?)?;
    m.add_function(wrap_pyfunction!(footprint_cells, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(simd_level, m)?)?;
    m.add_function(wrap_pyfunction!(simd_levels, m)?)?;
    m.add_function(wrap_pyfunction!(set_simd_level, m)?)?;
    Ok(())
}
