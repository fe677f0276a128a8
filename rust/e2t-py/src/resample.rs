//! Bindings of `e2t_core::resample`: `resample`, `Resampler`, `interp_to_times`.
//!
//! Inputs are numpy arrays of float64 or float32, 1-D `(T,)` or 2-D `(T, C)` (time-major);
//! outputs are float64. Every validation failure raises `ValueError`. The numeric work runs
//! with the GIL released.

use e2t_core::resample::{
    self as core, nominal_ratio, ResampleError, ResampleOptions, Resampler as CoreResampler, Sample,
};
use numpy::ndarray::{Array1, Array2};
use numpy::prelude::*;
use numpy::{PyArray1, PyArray2, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArray};
use pyo3::prelude::*;

use crate::arrays::{array2, data};
use crate::errors::{raise, value_error};

// The Python defaults `atten_db = 80.0, transition = 0.2` are `ResampleOptions::default()`
// (literals in the signatures so that Python shows them).

/// A validated numpy signal: its values in C order (borrowed when already contiguous) and
/// its shape as (frames, channels, ndim).
enum Signal<'py> {
    F64(PyReadonlyArrayDyn<'py, f64>),
    F32(PyReadonlyArrayDyn<'py, f32>),
}

struct Shape {
    frames: usize,
    channels: usize,
    ndim: usize,
}

fn shape_str(shape: &[usize]) -> String {
    match shape {
        [a] => format!("({a},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

impl<'py> Signal<'py> {
    /// `name` must be a float64/float32 ndarray, 1-D or 2-D with at least one column.
    fn extract(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<(Self, Shape)> {
        let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
            value_error(format!(
                "{name} must be a numpy ndarray of float64 or float32, got {}",
                obj.get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_else(|_| "?".into())
            ))
        })?;
        let shape = arr.shape().to_vec();
        let ndim = shape.len();
        if ndim != 1 && ndim != 2 {
            return Err(value_error(format!(
                "{name} must be 1-D (T,) or 2-D (T, C), got {ndim}-D array of shape {}",
                shape_str(&shape)
            )));
        }
        let channels = if ndim == 2 { shape[1] } else { 1 };
        if channels == 0 {
            return Err(value_error(format!(
                "{name} must have at least one channel, got shape {}",
                shape_str(&shape)
            )));
        }
        let sig = if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
            Signal::F64(
                a.try_readonly()
                    .map_err(|e| value_error(format!("{name} cannot be borrowed: {e}")))?,
            )
        } else if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
            Signal::F32(
                a.try_readonly()
                    .map_err(|e| value_error(format!("{name} cannot be borrowed: {e}")))?,
            )
        } else {
            return Err(value_error(format!(
                "{name} must have dtype float64 or float32, got {}",
                arr.dtype()
            )));
        };
        Ok((
            sig,
            Shape {
                frames: shape[0],
                channels,
                ndim,
            },
        ))
    }
}

/// Dispatch on the sample type with the GIL released.
fn with_values<R: Send>(
    py: Python<'_>,
    sig: &Signal<'_>,
    f64_fn: impl FnOnce(&[f64]) -> R + Send,
    f32_fn: impl FnOnce(&[f32]) -> R + Send,
) -> R {
    match sig {
        Signal::F64(a) => {
            let v = data(a);
            py.detach(|| f64_fn(&v))
        }
        Signal::F32(a) => {
            let v = data(a);
            py.detach(|| f32_fn(&v))
        }
    }
}

fn positive(v: i64, what: &str) -> PyResult<usize> {
    if v <= 0 {
        return Err(value_error(format!("{what} must be positive, got {v}")));
    }
    usize::try_from(v).map_err(|_| value_error(format!("{what} is too large")))
}

fn ratio(up: i64, down: i64) -> PyResult<(usize, usize)> {
    if up <= 0 || down <= 0 {
        return Err(value_error(format!(
            "up and down must be positive, got up={up}, down={down}"
        )));
    }
    core::reduce_ratio(up as usize, down as usize).map_err(raise)
}

fn options(atten_db: f64, transition: f64) -> ResampleOptions {
    ResampleOptions {
        atten_db,
        transition,
    }
}

/// Frame-major values -> (n, c) array, or (n,) when `ndim == 1`.
fn to_numpy<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    channels: usize,
    ndim: usize,
) -> PyResult<Bound<'py, PyAny>> {
    if ndim == 1 {
        Ok(Array1::from_vec(v).into_pyarray(py).into_any())
    } else {
        let n = v.len() / channels;
        Ok(array2(py, v, n, channels)?.into_any())
    }
}

/// resample(x, up, down, *, atten_db=80.0, transition=0.2)
///
/// Resample `x` (shape (T,) or (T, C), float64 or float32, time-major) by `up/down`.
/// Output: float64, shape (ceil(T*up/down),) or (ceil(T*up/down), C); output k is the
/// signal at input time k*down/up (no delay).
#[pyfunction]
#[pyo3(signature = (x, up, down, *, atten_db = 80.0, transition = 0.2))]
fn resample<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    up: i64,
    down: i64,
    atten_db: f64,
    transition: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let (up, down) = ratio(up, down)?;
    let opts = options(atten_db, transition);
    let (sig, shape) = Signal::extract(x, "x")?;
    let c = shape.channels;
    let y = with_values(
        py,
        &sig,
        |v| core::resample(v, c, up, down, &opts),
        |v| core::resample(v, c, up, down, &opts),
    )
    .map_err(raise)?;
    debug_assert_eq!(y.len(), core::output_len(shape.frames, up, down) * c);
    to_numpy(py, y, c, shape.ndim)
}

/// interp_to_times(x, t0, rate, times, *, up=None, down=None, atten_db=80.0, transition=0.2)
///
/// Values of `x` (sampled uniformly at `rate` from time `t0`) at the sorted float64
/// `times`: polyphase resampling by up/down onto the grid t0 + j*down/(up*rate), then
/// linear interpolation. With up and down both None the ratio is estimated from the
/// median spacing of `times`.
#[pyfunction]
#[pyo3(signature = (x, t0, rate, times, *, up = None, down = None,
                    atten_db = 80.0, transition = 0.2))]
#[allow(clippy::too_many_arguments)]
fn interp_to_times<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    t0: f64,
    rate: f64,
    times: &Bound<'py, PyAny>,
    up: Option<i64>,
    down: Option<i64>,
    atten_db: f64,
    transition: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let (sig, shape) = Signal::extract(x, "x")?;
    let t_arr = times
        .cast::<PyArrayDyn<f64>>()
        .map_err(|_| value_error("times must be a 1-D numpy ndarray of float64"))?;
    if t_arr.ndim() != 1 {
        return Err(value_error(format!(
            "times must be 1-D, got shape {}",
            shape_str(t_arr.shape())
        )));
    }
    let t_ro = t_arr
        .try_readonly()
        .map_err(|e| value_error(format!("times cannot be borrowed: {e}")))?;
    let t = data(&t_ro);
    if !(rate.is_finite() && rate > 0.0) {
        return Err(value_error(format!(
            "rate must be positive and finite, got {rate}"
        )));
    }
    let (up, down) = match (up, down) {
        (None, None) => nominal_ratio(&t, rate),
        (u, d) => ratio(u.unwrap_or(1), d.unwrap_or(1))?,
    };
    let opts = options(atten_db, transition);
    let c = shape.channels;
    let t: &[f64] = &t;
    let y = with_values(
        py,
        &sig,
        |v| core::interp_to_times(v, c, t0, rate, t, up, down, &opts),
        |v| core::interp_to_times(v, c, t0, rate, t, up, down, &opts),
    )
    .map_err(raise)?;
    to_numpy(py, y, c, shape.ndim)
}

/// Resampler(channels, up, down, *, atten_db=80.0, transition=0.2)
///
/// Streaming resampler. `process(block)` takes (n, channels) blocks of any n (or (n,) when
/// channels == 1) and returns the (m, channels) outputs computable so far; `finish()`
/// returns the rest and resets for a new stream. The concatenated outputs equal
/// `resample(x, up, down)` of the concatenated blocks.
#[pyclass(module = "e2t._core", name = "Resampler")]
struct PyResampler {
    inner: CoreResampler,
}

#[pymethods]
impl PyResampler {
    #[new]
    #[pyo3(signature = (channels, up, down, *, atten_db = 80.0, transition = 0.2))]
    fn new(channels: i64, up: i64, down: i64, atten_db: f64, transition: f64) -> PyResult<Self> {
        let channels = positive(channels, "channels")?;
        let (up, down) = ratio(up, down)?;
        let inner = CoreResampler::new(channels, up, down, &options(atten_db, transition))
            .map_err(raise)?;
        Ok(Self { inner })
    }

    /// Feed a block; return the outputs it completes, shape (m, channels).
    fn process<'py>(
        &mut self,
        py: Python<'py>,
        block: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (sig, shape) = Signal::extract(block, "block")?;
        let c = self.inner.channels();
        if shape.channels != c || (shape.ndim == 1 && c != 1) {
            let got = if shape.ndim == 1 {
                format!("({},)", shape.frames)
            } else {
                format!("({}, {})", shape.frames, shape.channels)
            };
            return Err(value_error(format!(
                "block must have shape (n, {c}){}, got {got}",
                if c == 1 { " or (n,)" } else { "" }
            )));
        }
        let inner = &mut self.inner;
        let y = match &sig {
            Signal::F64(a) => {
                let v = data(a);
                py.detach(|| process_block(inner, &v))
            }
            Signal::F32(a) => {
                let v = data(a);
                py.detach(|| process_block(inner, &v))
            }
        }
        .map_err(raise)?;
        let n = y.len() / c;
        Ok(Array2::from_shape_vec((n, c), y)
            .expect("whole frames")
            .into_pyarray(py))
    }

    /// End of the stream: the remaining outputs, shape (m, channels); then reset.
    fn finish<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let c = self.inner.channels();
        let inner = &mut self.inner;
        let y = py
            .detach(|| {
                let mut out = Vec::new();
                inner.finish(&mut out).map(|_| out)
            })
            .map_err(raise)?;
        let n = y.len() / c;
        Ok(Array2::from_shape_vec((n, c), y)
            .expect("whole frames")
            .into_pyarray(py))
    }

    /// Drop the stream state without producing the remaining outputs.
    fn reset(&mut self) {
        self.inner.reset();
    }

    /// Number of channels.
    #[getter]
    fn channels(&self) -> usize {
        self.inner.channels()
    }

    /// Reduced interpolation factor.
    #[getter]
    fn up(&self) -> usize {
        self.inner.up()
    }

    /// Reduced decimation factor.
    #[getter]
    fn down(&self) -> usize {
        self.inner.down()
    }

    /// Prototype lowpass taps at the rate up*fs_in (odd length, symmetric, sum `up`);
    /// `[1.0]` for the identity ratio.
    #[getter]
    fn taps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        match self.inner.filter() {
            Some(f) => PyArray1::from_slice(py, &f.taps),
            None => PyArray1::from_slice(py, &[1.0]),
        }
    }

    /// Input samples received in the current stream.
    #[getter]
    fn samples_in(&self) -> u64 {
        self.inner.samples_in()
    }

    /// Output samples produced in the current stream.
    #[getter]
    fn samples_out(&self) -> u64 {
        self.inner.samples_out()
    }

    fn __repr__(&self) -> String {
        format!(
            "Resampler(channels={}, up={}, down={}, taps={})",
            self.inner.channels(),
            self.inner.up(),
            self.inner.down(),
            self.inner.filter().map_or(1, |f| f.taps.len())
        )
    }
}

fn process_block<T: Sample>(r: &mut CoreResampler, v: &[T]) -> Result<Vec<f64>, ResampleError> {
    let mut out = Vec::new();
    r.process(v, &mut out)?;
    Ok(out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(resample, m)?)?;
    m.add_function(wrap_pyfunction!(interp_to_times, m)?)?;
    m.add_class::<PyResampler>()?;
    Ok(())
}
