//! Camera pose refinement (paper sec. III-B, eq. 4): maximise the summed confidence
//! L(T_ts) = sum_{p : d*(p) > 0} C(p) of the flow-to-depth layer over the relative pose.
//!
//! The objective is invariant to the scale of the translation (scaling t scales d* and
//! leaves eps unchanged), so |t| is kept from the initial pose and the search runs over
//! rotation and translation direction only: five parameters of a local perturbation
//! `R = Exp([w]) R0`, `t = |t0| (t0^ + b1 e1 + b2 e2) / |t0^ + b1 e1 + b2 e2|` with
//! e1, e2 spanning the plane orthogonal to t0. The paper bounds the rotation with
//! L-BFGS-B; around the current pose no bounds are needed, so this is argmin's L-BFGS
//! (More-Thuente line search) with exact gradients, restarted from its own result
//! while the objective improves.
//!
//! Optionally the initial rotation's accuracy is known (an IMU, odometry): then the
//! objective is the posterior -mean C + kappa/2 (|Log(R R0^T)| / sigma_R)^2, a Gaussian
//! prior of standard deviation sigma_R on the rotation change. With narrow,
//! rotation-heavy indoor pairs the confidence alone hardly tells a small rotation from a
//! change of translation direction, and the prior keeps that trade from drifting.

use std::sync::Mutex;

use argmin::core::{CostFunction, Executor, Gradient, State};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use nalgebra::{Matrix3, Rotation3, Translation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::{Intrinsics, Pose};
use crate::error::{Error, Result};
use crate::grid::FlowField;
use crate::proposal::{PixelSample, Sampling, TwoView, objective, objective_gradient};

/// Knobs of the refinement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineOptions {
    /// Pixels the objective sums over: the image is subsampled on a regular grid down to
    /// at most this many.
    pub max_pixels: usize,
    /// L-BFGS runs (each restarted from the last result) before giving up improving.
    pub max_rounds: usize,
    /// Iterations per L-BFGS run.
    pub max_iterations: u64,
    /// Standard deviation in degrees of the initial rotation's error, for a Gaussian prior
    /// on the rotation change; `None`: no prior (the paper's objective alone).
    pub rotation_prior_deg: Option<f64>,
    /// After refining each pose, bring the translations of a target's sources, and so its
    /// flow proposals, to one scale by where the proposals agree ([`crate::scale`]).
    pub align_scales: bool,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions { max_pixels: 16_384, max_rounds: 6, max_iterations: 60, rotation_prior_deg: None, align_scales: true }
    }
}

impl RefineOptions {
    pub fn validate(&self) -> Result<()> {
        if self.max_pixels == 0 || self.max_rounds == 0 || self.max_iterations == 0 {
            return Err(Error::invalid("options.refine_options", "max_pixels, max_rounds and max_iterations must be >= 1"));
        }
        if self.max_rounds > MAX_ROUNDS || self.max_iterations > MAX_ITERATIONS {
            return Err(Error::invalid(
                "options.refine_options",
                format!("max_rounds must be at most {MAX_ROUNDS} and max_iterations at most {MAX_ITERATIONS}, got {} and {}", self.max_rounds, self.max_iterations),
            ));
        }
        let (narrowest, widest) = ROTATION_PRIOR_RANGE_DEG;
        if let Some(sd) = self.rotation_prior_deg && !(narrowest..=widest).contains(&sd) {
            return Err(Error::invalid("options.refine_options.rotation_prior_deg", format!("must be between {narrowest} and {widest} degrees, got {sd}")));
        }
        Ok(())
    }
}

/// Most L-BFGS runs and iterations per run a request may ask for: far more than the
/// refinement uses (it stops once the objective stops improving; the defaults are 6 and
/// 60), and a bound on how long one request holds a worker.
pub const MAX_ROUNDS: usize = 100;
pub const MAX_ITERATIONS: u64 = 10_000;

/// Range of the rotation prior's standard deviation, degrees: no instrument knows a
/// rotation better than the lower end (far below it kappa / sigma_R^2 overflows), and past
/// a half turn there is nothing left to constrain.
pub const ROTATION_PRIOR_RANGE_DEG: (f64, f64) = (1e-3, 180.0);

/// kappa of the rotation prior, in units of mean confidence: chosen on 7-Scenes
/// redkitchen frames 0-199 (training frames) with poses perturbed by 1 deg / 5 cm, where
/// 0.002-0.02 all beat no prior and 0.01 was best.
pub const ROTATION_PRIOR_WEIGHT: f64 = 0.01;

/// The prior term kappa/2 (|v| / sigma_R)^2 with v = Log(R R0^T); its gradient with
/// respect to v is stiffness * v.
#[derive(Clone, Copy)]
struct RotationPrior {
    initial: Rotation3<f64>,
    /// kappa / sigma_R^2 (radians).
    stiffness: f64,
}

impl RotationPrior {
    fn new(initial: &Pose, options: &RefineOptions) -> Option<Self> {
        options.rotation_prior_deg.map(|sd| RotationPrior { initial: initial.rotation, stiffness: ROTATION_PRIOR_WEIGHT / sd.to_radians().powi(2) })
    }

    /// (penalty, v).
    fn at(&self, rotation: &Rotation3<f64>) -> (f64, Vector3<f64>) {
        let v = (rotation * self.initial.inverse()).scaled_axis();
        (0.5 * self.stiffness * v.norm_squared(), v)
    }
}

/// The refined pose and how the refinement went. Objectives are the mean confidence over
/// the sampled pixels (L / number of sampled pixels), in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refinement {
    pub t_ts: Pose,
    pub objective_before: f64,
    pub objective_after: f64,
    /// L-BFGS iterations over all rounds.
    pub iterations: u64,
    /// Objective-and-gradient evaluations over all rounds.
    pub evaluations: u64,
    pub rounds: usize,
    pub sampled_pixels: usize,
}

/// Refines T_ts (target -> source) by maximising the summed confidence of the
/// flow-to-depth layer for `flow` (paper eq. 4).
pub fn refine_pose(
    flow: &FlowField,
    k_target: &Intrinsics,
    k_source: &Intrinsics,
    initial: &Pose,
    sigma: f64,
    options: &RefineOptions,
) -> Result<Refinement> {
    options.validate()?;
    let t_norm = initial.translation.vector.norm();
    if !(t_norm > 1e-12) {
        return Err(Error::invalid("pose", "cannot refine a relative pose with no translation (zero baseline)"));
    }
    let pixels = PixelSample::new(flow, Sampling::at_most(flow.width, flow.height, options.max_pixels));
    let sampled_pixels = pixels.len().max(1);
    let prior = RotationPrior::new(initial, options);
    let mean_objective =
        |pose: &Pose| objective(&pixels, &TwoView { k_target, k_source, t_ts: pose }, sigma) / sampled_pixels as f64;
    // The search maximises the mean confidence less the prior's penalty.
    let penalty = |rotation: &Rotation3<f64>| prior.map_or(0.0, |p| p.at(rotation).0);
    let before = mean_objective(initial);
    let mut best = before - penalty(&initial.rotation);
    let mut result = Refinement {
        t_ts: *initial,
        objective_before: before,
        objective_after: before,
        iterations: 0,
        evaluations: 0,
        rounds: 0,
        sampled_pixels,
    };
    while result.rounds < options.max_rounds {
        let problem = PoseProblem::new(&pixels, k_target, k_source, result.t_ts, sigma, prior);
        let solver = LBFGS::new(MoreThuenteLineSearch::new(), 7)
            .with_tolerance_grad(1e-8)
            .and_then(|s| s.with_tolerance_cost(1e-9))
            .map_err(|e| Error::Internal(format!("L-BFGS set-up: {e}")))?;
        // A failed line search (e.g. at the kink of |e| at the optimum) ends the round;
        // the best point evaluated so far is kept either way.
        let run = Executor::new(ProblemRef(&problem), solver)
            .configure(|state| state.param(vec![0.0; 5]).max_iters(options.max_iterations))
            .run();
        result.rounds += 1;
        result.iterations += run.as_ref().map_or(0, |r| r.state().get_iter());
        let book = problem.best.into_inner().unwrap_or_else(|e| e.into_inner());
        result.evaluations += book.evaluations;
        let Some((y, _)) = book.point else { break };
        let candidate = problem_pose(&result.t_ts, &y, t_norm);
        let confidence = mean_objective(&candidate);
        let value = confidence - penalty(&candidate.rotation);
        if value <= best + 1e-9 {
            break;
        }
        best = value;
        result.t_ts = candidate;
        result.objective_after = confidence;
    }
    Ok(result)
}

/// The pose at parameters y = (w, b) around `base`.
fn problem_pose(base: &Pose, y: &[f64], t_norm: f64) -> Pose {
    let rotation = Rotation3::new(Vector3::new(y[0], y[1], y[2])) * base.rotation;
    let (dir, e1, e2) = direction_frame(&base.translation.vector);
    let u = dir + e1 * y[3] + e2 * y[4];
    Pose::from_parts(Translation3::from(u * (t_norm / u.norm())), rotation)
}

/// Unit translation direction and two unit vectors completing an orthonormal frame.
fn direction_frame(t: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let dir = t.normalize();
    let least_aligned = (0..3).min_by(|&i, &j| dir[i].abs().total_cmp(&dir[j].abs())).unwrap_or(0);
    let e1 = dir.cross(&Vector3::ith(least_aligned, 1.0)).normalize();
    (dir, e1, dir.cross(&e1))
}

/// Left Jacobian of SO(3): Exp(w + dw) = Exp(J(w) dw) Exp(w) to first order.
fn left_jacobian(w: &Vector3<f64>) -> Matrix3<f64> {
    let theta = w.norm();
    let k = w.cross_matrix();
    let (a, b) = if theta < 1e-5 {
        (0.5 - theta * theta / 24.0, 1.0 / 6.0 - theta * theta / 120.0)
    } else {
        ((1.0 - theta.cos()) / (theta * theta), (theta - theta.sin()) / (theta * theta * theta))
    };
    Matrix3::identity() + k * a + k * k * b
}

struct PoseProblem<'a> {
    pixels: &'a PixelSample,
    k_target: &'a Intrinsics,
    k_source: &'a Intrinsics,
    base: Pose,
    t_norm: f64,
    sigma: f64,
    inv_pixels: f64,
    prior: Option<RotationPrior>,
    best: Mutex<Evaluations>,
}

#[derive(Default)]
struct Evaluations {
    /// The last point evaluated with its cost and gradient (line searches ask for both).
    last: Option<(Vec<f64>, f64, Vec<f64>)>,
    /// The lowest-cost point evaluated: (parameters, cost).
    point: Option<(Vec<f64>, f64)>,
    evaluations: u64,
}

impl<'a> PoseProblem<'a> {
    fn new(pixels: &'a PixelSample, k_target: &'a Intrinsics, k_source: &'a Intrinsics, base: Pose, sigma: f64, prior: Option<RotationPrior>) -> Self {
        PoseProblem {
            pixels,
            k_target,
            k_source,
            base,
            t_norm: base.translation.vector.norm(),
            sigma,
            inv_pixels: 1.0 / pixels.len().max(1) as f64,
            prior,
            best: Mutex::new(Evaluations::default()),
        }
    }

    /// Cost -L / n and its gradient at y (cached: the line search asks for both).
    ///
    /// A cost or gradient that is not finite (a confidence scale or prior at the edge of
    /// f64) is an error that ends the L-BFGS run, whose line search would otherwise never
    /// end; the round keeps the best finite point.
    fn evaluate(&self, y: &[f64]) -> std::result::Result<(f64, Vec<f64>), argmin::core::Error> {
        let mut book = self.best.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((ly, cost, grad)) = &book.last && ly.as_slice() == y {
            return Ok((*cost, grad.clone()));
        }
        let pose = problem_pose(&self.base, y, self.t_norm);
        let view = TwoView { k_target: self.k_target, k_source: self.k_source, t_ts: &pose };
        let og = objective_gradient(self.pixels, &view, self.sigma);
        let mut cost = -og.value * self.inv_pixels;
        // Rotation: chain the left-perturbation gradient through Exp.
        let w = Vector3::new(y[0], y[1], y[2]);
        let j_w = left_jacobian(&w).transpose();
        let mut g_w = j_w * og.grad_rotation * -self.inv_pixels;
        if let Some(prior) = &self.prior {
            // v = Log(Exp(w) R_base R0^T): dv = J_l(v)^-1 J_l(w) dw, and J_l(v)^-T v = v.
            let (penalty, v) = prior.at(&pose.rotation);
            cost += penalty;
            g_w += j_w * v * prior.stiffness;
        }
        // Direction: t = |t0| u / |u|, dt/du = |t0| (I - u^ u^T) / |u|.
        let (dir, e1, e2) = direction_frame(&self.base.translation.vector);
        let u = dir + e1 * y[3] + e2 * y[4];
        let un = u.norm();
        let uh = u / un;
        let g_u = (og.grad_translation - uh * uh.dot(&og.grad_translation)) * (self.t_norm / un);
        let grad = vec![g_w.x, g_w.y, g_w.z, -g_u.dot(&e1) * self.inv_pixels, -g_u.dot(&e2) * self.inv_pixels];
        book.evaluations += 1;
        if !cost.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            return Err(argmin::core::Error::msg(format!("pose refinement: the objective is not finite ({cost})")));
        }
        if book.point.as_ref().is_none_or(|(_, c)| cost < *c) {
            book.point = Some((y.to_vec(), cost));
        }
        book.last = Some((y.to_vec(), cost, grad.clone()));
        Ok((cost, grad))
    }
}

/// argmin takes its problem by value; this lends it ours so the evaluation book survives.
struct ProblemRef<'p, 'a>(&'p PoseProblem<'a>);

impl CostFunction for ProblemRef<'_, '_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, y: &Self::Param) -> std::result::Result<f64, argmin::core::Error> {
        self.0.evaluate(y).map(|(cost, _)| cost)
    }
}

impl Gradient for ProblemRef<'_, '_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;

    fn gradient(&self, y: &Self::Param) -> std::result::Result<Vec<f64>, argmin::core::Error> {
        self.0.evaluate(y).map(|(_, grad)| grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn left_jacobian_matches_the_exponential() {
        let w = Vector3::new(0.3, -0.2, 0.5);
        let dw = Vector3::new(1e-7, -2e-7, 0.5e-7);
        let lhs = Rotation3::new(w + dw);
        let rhs = Rotation3::new(left_jacobian(&w) * dw) * Rotation3::new(w);
        assert!((lhs.matrix() - rhs.matrix()).abs().max() < 1e-13);
        let small = Vector3::new(1e-7, 0.0, 0.0);
        assert!((left_jacobian(&small) - Matrix3::identity()).abs().max() < 1e-7);
    }

    #[test]
    fn parameters_keep_the_translation_norm() {
        let base = Pose::new(Vector3::new(0.1, -0.2, 1.5), Vector3::new(0.01, 0.02, 0.03));
        let n = base.translation.vector.norm();
        let p = problem_pose(&base, &[0.0, 0.0, 0.0, 0.3, -0.1], n);
        assert!((p.translation.vector.norm() - n).abs() < 1e-12);
        let same = problem_pose(&base, &[0.0; 5], n);
        assert!((same.to_homogeneous() - base.to_homogeneous()).abs().max() < 1e-15);
    }

    #[test]
    fn zero_baseline_is_an_error() {
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 2.0, cy: 2.0 };
        let flow = crate::grid::Grid::filled(4, 4, [0.0f32, 0.0]);
        let e = refine_pose(&flow, &k, &k, &Pose::identity(), 1.0, &RefineOptions::default()).unwrap_err();
        assert!(e.to_string().contains("zero baseline"));
    }

    fn scene() -> crate::synthetic::TwoViewScene {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        crate::synthetic::two_view_scene(&mut rng, 96, 72, crate::synthetic::Motion::Sideways, crate::select::ScenePreset::Indoor)
    }

    #[test]
    fn prior_gradient_matches_central_differences() {
        let s = scene();
        let initial = Pose::from_parts(s.t_ts.translation, Rotation3::new(Vector3::new(0.01, -0.02, 0.015)) * s.t_ts.rotation);
        let options = RefineOptions { rotation_prior_deg: Some(0.5), ..Default::default() };
        let pixels = PixelSample::new(&s.flow, Sampling::at_most(s.flow.width, s.flow.height, 4096));
        let base = Pose::from_parts(initial.translation, Rotation3::new(Vector3::new(-0.004, 0.003, 0.002)) * initial.rotation);
        let problem = PoseProblem::new(&pixels, &s.k_target, &s.k_source, base, 2.0, RotationPrior::new(&initial, &options));
        let y = [0.002, -0.001, 0.003, 0.01, -0.02];
        let (_, grad) = problem.evaluate(&y).unwrap();
        for i in 0..5 {
            let h = 1e-6;
            let (mut a, mut b) = (y.to_vec(), y.to_vec());
            a[i] += h;
            b[i] -= h;
            let numeric = (problem.evaluate(&a).unwrap().0 - problem.evaluate(&b).unwrap().0) / (2.0 * h);
            assert!((numeric - grad[i]).abs() <= 1e-4 * numeric.abs().max(1e-3), "component {i}: {numeric} vs {}", grad[i]);
        }
    }

    #[test]
    fn prior_holds_the_rotation_near_the_initial_one() {
        let s = scene();
        let initial = Pose::from_parts(s.t_ts.translation, Rotation3::new(Vector3::new(0.0, 0.02, 0.0)) * s.t_ts.rotation);
        let change = |options: &RefineOptions| {
            let r = refine_pose(&s.flow, &s.k_target, &s.k_source, &initial, 2.0, options).unwrap();
            crate::camera::rotation_error_deg(&r.t_ts, &initial)
        };
        let free = change(&RefineOptions::default());
        let tight = change(&RefineOptions { rotation_prior_deg: Some(0.01), ..Default::default() });
        assert!(free > 0.9, "without a prior the exact flow pulls the rotation back to the truth: moved {free} deg");
        assert!(tight < 0.5 * free, "a tight prior must hold the rotation: moved {tight} deg vs {free} deg");
    }

    #[test]
    fn bad_prior_is_an_error() {
        let s = scene();
        for sd in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e-300, 9e-4, 181.0, 1e300] {
            let options = RefineOptions { rotation_prior_deg: Some(sd), ..Default::default() };
            let e = refine_pose(&s.flow, &s.k_target, &s.k_source, &s.t_ts, 2.0, &options).unwrap_err();
            assert!(e.to_string().contains("rotation_prior_deg: must be between 0.001 and 180 degrees"), "{e}");
        }
        for sd in [1e-3, 180.0] {
            let options = RefineOptions { rotation_prior_deg: Some(sd), ..Default::default() };
            refine_pose(&s.flow, &s.k_target, &s.k_source, &s.t_ts, 2.0, &options).unwrap();
        }
        for options in [RefineOptions { max_rounds: 101, ..Default::default() }, RefineOptions { max_iterations: 10_001, ..Default::default() }] {
            let e = refine_pose(&s.flow, &s.k_target, &s.k_source, &s.t_ts, 2.0, &options).unwrap_err();
            assert!(e.to_string().contains("max_rounds must be at most 100 and max_iterations at most 10000"), "{e}");
        }
    }

    #[test]
    fn a_non_finite_objective_ends_the_search() {
        // A prior whose kappa / sigma_R^2 overflowed (sigma_R = 1e-300 deg, before the range
        // above) gave a NaN cost, and the line search never returned.
        let s = scene();
        let pixels = PixelSample::new(&s.flow, Sampling::at_most(s.flow.width, s.flow.height, 4096));
        let prior = RotationPrior { initial: s.t_ts.rotation, stiffness: f64::INFINITY };
        let problem = PoseProblem::new(&pixels, &s.k_target, &s.k_source, s.t_ts, 2.0, Some(prior));
        assert!(problem.evaluate(&[0.0; 5]).is_err());
        let solver = LBFGS::new(MoreThuenteLineSearch::new(), 7);
        let run = Executor::new(ProblemRef(&problem), solver).configure(|state| state.param(vec![0.0; 5]).max_iters(60)).run();
        assert!(run.is_err(), "the run ends with the evaluation's error");
        assert!(problem.best.into_inner().unwrap().point.is_none(), "no non-finite point is kept");
    }
}
