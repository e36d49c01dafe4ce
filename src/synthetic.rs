//! Procedural scenes with exact geometry: textured planes and axis-aligned boxes,
//! ray-cast analytically. They give the tests, the benches and the training set data
//! whose depth, poses and flow are known exactly.
//!
//! Scene coordinates use the camera axes (x right, y down, z forward); a camera at the
//! identity pose sits at the origin looking down +z.

use nalgebra::{Point3, Rotation3, Translation3, Vector3};
use rand::Rng;
use rayon::prelude::*;

use crate::camera::{Intrinsics, Pose};
use crate::grid::{FlowField, Grid, RgbImage, ScalarMap};
use crate::select::ScenePreset;

/// A surface of the scene.
#[derive(Debug, Clone, Copy)]
pub enum Surface {
    /// Points X with normal . X = offset.
    Plane { normal: Vector3<f64>, offset: f64 },
    /// An axis-aligned box.
    Cuboid { min: Point3<f64>, max: Point3<f64> },
}

/// Surfaces plus a seed for their texture.
#[derive(Debug, Clone)]
pub struct Scene {
    pub surfaces: Vec<Surface>,
    pub texture_seed: u64,
}

impl Surface {
    /// Ray parameter of the first hit at s > 0 along origin + s dir.
    fn hit(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        match *self {
            Surface::Plane { normal, offset } => {
                let denom = normal.dot(dir);
                let s = (offset - normal.dot(&origin.coords)) / denom;
                (denom.abs() > 1e-15 && s > 0.0).then_some(s)
            }
            Surface::Cuboid { min, max } => {
                let (mut enter, mut exit) = (f64::NEG_INFINITY, f64::INFINITY);
                for i in 0..3 {
                    let inv = 1.0 / dir[i];
                    let (a, b) = ((min[i] - origin[i]) * inv, (max[i] - origin[i]) * inv);
                    enter = enter.max(a.min(b));
                    exit = exit.min(a.max(b));
                }
                (enter <= exit && enter > 0.0).then_some(enter)
            }
        }
    }
}

impl Scene {
    /// A street: road 1.65 m below the camera, building fronts either side, a far wall,
    /// and car-sized boxes on the road ahead.
    pub fn street(rng: &mut impl Rng) -> Scene {
        let mut surfaces = vec![
            plane(Vector3::y(), 1.65),
            plane(Vector3::x(), rng.random_range(6.0..10.0)),
            plane(-Vector3::x(), rng.random_range(6.0..10.0)),
            plane(Vector3::z(), rng.random_range(60.0..79.0)),
        ];
        for _ in 0..rng.random_range(3..7) {
            let (x, z) = (rng.random_range(-5.0..5.0), rng.random_range(6.0..45.0));
            let (w, h, l) = (rng.random_range(1.6..2.0), rng.random_range(1.3..1.8), rng.random_range(3.5..4.8));
            surfaces.push(cuboid([x - w / 2.0, 1.65 - h, z], [x + w / 2.0, 1.65, z + l]));
        }
        Scene { surfaces, texture_seed: rng.random() }
    }

    /// A room: floor, ceiling, side walls, a back wall 4-6 m away and furniture boxes.
    pub fn room(rng: &mut impl Rng) -> Scene {
        let floor = rng.random_range(1.0..1.4);
        let mut surfaces = vec![
            plane(Vector3::y(), floor),
            plane(-Vector3::y(), rng.random_range(1.2..1.6)),
            plane(Vector3::x(), rng.random_range(2.0..3.0)),
            plane(-Vector3::x(), rng.random_range(2.0..3.0)),
            plane(Vector3::z(), rng.random_range(4.0..6.0)),
            plane(-Vector3::z(), rng.random_range(2.0..3.0)),
        ];
        for _ in 0..rng.random_range(2..5) {
            let (x, z) = (rng.random_range(-1.8..1.8), rng.random_range(1.5..3.5));
            let (w, h, l) = (rng.random_range(0.3..1.0), rng.random_range(0.3..1.2), rng.random_range(0.3..0.8));
            surfaces.push(cuboid([x - w / 2.0, floor - h, z], [x + w / 2.0, floor, z + l]));
        }
        Scene { surfaces, texture_seed: rng.random() }
    }

    /// Distance along a ray to the nearest surface.
    fn cast(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        self.surfaces.iter().filter_map(|s| s.hit(origin, dir)).min_by(f64::total_cmp)
    }

    /// The z-depth (0 where no surface) and the textured image seen by a camera with
    /// intrinsics `k` and camera-to-scene pose `c2w`.
    pub fn render(&self, k: &Intrinsics, c2w: &Pose, width: usize, height: usize) -> (ScalarMap, RgbImage) {
        let origin = Point3::from(c2w.translation.vector);
        let rows: Vec<(Vec<f32>, Vec<[u8; 3]>)> = (0..height)
            .into_par_iter()
            .map(|r| {
                (0..width)
                    .map(|c| {
                        let ray = Vector3::new((c as f64 - k.cx) / k.fx, (r as f64 - k.cy) / k.fy, 1.0);
                        let dir = c2w.rotation * ray;
                        match self.cast(&origin, &dir) {
                            Some(s) => (s as f32, texture(&(origin + dir * s), self.texture_seed)),
                            None => (0.0, [0, 0, 0]),
                        }
                    })
                    .unzip()
            })
            .collect();
        let (depth, image): (Vec<Vec<f32>>, Vec<Vec<[u8; 3]>>) = rows.into_iter().unzip();
        (
            Grid { width, height, data: depth.concat() },
            Grid { width, height, data: image.concat() },
        )
    }
}

/// `truth` off by exactly `rot_deg` in rotation and `dir_deg` in translation direction,
/// about random axes, with |t| scaled by `scale`: the initial pose of a noisy sensor.
pub fn perturbed_pose(truth: &Pose, rot_deg: f64, dir_deg: f64, scale: f64, rng: &mut impl Rng) -> Pose {
    let rotation = Rotation3::new(jitter(rng, 1.0).normalize() * rot_deg.to_radians()) * truth.rotation;
    let t = truth.translation.vector;
    let bend_axis = t.cross(&jitter(rng, 1.0)).normalize();
    let t = Rotation3::new(bend_axis * dir_deg.to_radians()) * t * scale;
    Pose::from_parts(Translation3::from(t), rotation)
}

/// A vector with coordinates uniform in [-scale, scale].
fn jitter(rng: &mut impl Rng, scale: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.random_range(-scale..scale))
}

fn plane(normal: Vector3<f64>, offset: f64) -> Surface {
    Surface::Plane { normal, offset }
}

fn cuboid(min: [f64; 3], max: [f64; 3]) -> Surface {
    Surface::Cuboid { min: Point3::from(min), max: Point3::from(max) }
}

/// The exact rigid flow target -> source of a target depth map: pixel p with depth d is
/// seen at pi(K_s (R d K_t^-1 p + t)). NaN where there is no depth or the point is not in
/// front of the source camera.
pub fn rigid_flow(depth: &ScalarMap, k_target: &Intrinsics, k_source: &Intrinsics, t_ts: &Pose) -> FlowField {
    let data = depth
        .data
        .par_iter()
        .enumerate()
        .map(|(i, &d)| {
            let (r, c) = ((i / depth.width) as f64, (i % depth.width) as f64);
            let x = Point3::new((c - k_target.cx) / k_target.fx, (r - k_target.cy) / k_target.fy, 1.0) * d as f64;
            let xs = t_ts * x;
            if d <= 0.0 || xs.z <= 1e-9 {
                return [f32::NAN; 2];
            }
            let u = k_source.fx * xs.x / xs.z + k_source.cx;
            let v = k_source.fy * xs.y / xs.z + k_source.cy;
            [(u - c) as f32, (v - r) as f32]
        })
        .collect();
    Grid { width: depth.width, height: depth.height, data }
}

/// Multi-octave value noise of a scene point, as RGB: detailed enough for flow at any
/// distance, deterministic in the seed.
fn texture(x: &Point3<f64>, seed: u64) -> [u8; 3] {
    let mut rgb = [0.0f64; 3];
    let mut amplitude = 0.5;
    let mut frequency = 1.3;
    for octave in 0..5u64 {
        for (ch, v) in rgb.iter_mut().enumerate() {
            *v += amplitude * value_noise(&(x.coords * frequency), seed ^ (octave * 3 + ch as u64).wrapping_mul(0x9E37_79B9));
        }
        amplitude *= 0.55;
        frequency *= 2.7;
    }
    rgb.map(|v| (v * 255.0 / 1.1).clamp(0.0, 255.0) as u8)
}

fn value_noise(p: &Vector3<f64>, seed: u64) -> f64 {
    let base = p.map(f64::floor);
    let f = p - base;
    let s = f.map(|t| t * t * (3.0 - 2.0 * t));
    let mut sum = 0.0;
    for corner in 0..8u32 {
        let o = Vector3::new((corner & 1) as f64, ((corner >> 1) & 1) as f64, ((corner >> 2) & 1) as f64);
        let weight: f64 = (0..3).map(|i| if o[i] > 0.0 { s[i] } else { 1.0 - s[i] }).product();
        sum += weight * lattice_hash(&(base + o), seed);
    }
    sum
}

/// A hash of a lattice point to [0, 1).
fn lattice_hash(p: &Vector3<f64>, seed: u64) -> f64 {
    let mut h = seed ^ 0x51_7CC1_B727_220A;
    for v in p.iter() {
        h ^= (*v as i64 as u64).wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(h << 6).wrapping_add(h >> 2);
        h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 31;
    }
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// How the camera moves between the target and the source view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Motion {
    /// Mostly along the optical axis, the focus of expansion inside the image.
    Forward,
    /// Mostly along x, the epipole far outside the image.
    Sideways,
    /// A rotation of 5-15 degrees about a random axis, translation in any direction.
    Rotating,
}

impl Motion {
    pub const ALL: [Motion; 3] = [Motion::Forward, Motion::Sideways, Motion::Rotating];
}

/// A random two-view configuration with its exact target depth and flow.
#[derive(Debug, Clone)]
pub struct TwoViewScene {
    pub k_target: Intrinsics,
    pub k_source: Intrinsics,
    /// Target camera -> source camera.
    pub t_ts: Pose,
    pub depth: ScalarMap,
    pub flow: FlowField,
    pub motion: Motion,
}

/// Draws intrinsics (source focal length and principal point differing by a few percent
/// half of the time), a street (outdoor) or a room (indoor), and a relative pose of the
/// given kind whose baseline exceeds the preset's source-selection threshold.
pub fn two_view_scene(rng: &mut impl Rng, width: usize, height: usize, motion: Motion, setting: ScenePreset) -> TwoViewScene {
    let (w, h) = (width as f64, height as f64);
    let fx = w * rng.random_range(0.55..1.1);
    let k_target = Intrinsics {
        fx,
        fy: fx * rng.random_range(0.97..1.03),
        cx: w * rng.random_range(0.45..0.55) - 0.5,
        cy: h * rng.random_range(0.45..0.55) - 0.5,
    };
    let k_source = if rng.random_bool(0.5) {
        k_target
    } else {
        Intrinsics {
            fx: k_target.fx * rng.random_range(0.97..1.03),
            fy: k_target.fy * rng.random_range(0.97..1.03),
            cx: k_target.cx + w * rng.random_range(-0.02..0.02),
            cy: k_target.cy + h * rng.random_range(-0.02..0.02),
        }
    };
    let scene = match setting {
        ScenePreset::Outdoor => Scene::street(rng),
        ScenePreset::Indoor => Scene::room(rng),
    };
    let threshold = setting.min_baseline_m();
    let baseline = rng.random_range(threshold * 1.05..threshold * 3.0);
    let (direction, axis_angle) = match motion {
        Motion::Forward => (Vector3::z() + jitter(rng, 0.15), jitter(rng, 2f64.to_radians())),
        Motion::Sideways => {
            let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            (Vector3::x() * side + jitter(rng, 0.2), jitter(rng, 3f64.to_radians()))
        }
        Motion::Rotating => {
            let axis = jitter(rng, 1.0).normalize();
            (jitter(rng, 1.0), axis * rng.random_range(5f64..15.0).to_radians())
        }
    };
    let translation = direction.normalize() * baseline;
    // The source camera in the scene (= target camera) frame; T_ts is its inverse.
    let c2w_source = Pose::new(translation, axis_angle);
    let t_ts = c2w_source.inverse();
    let (depth, _) = scene.render(&k_target, &Pose::identity(), width, height);
    let flow = rigid_flow(&depth, &k_target, &k_source, &t_ts);
    TwoViewScene { k_target, k_source, t_ts, depth, flow, motion }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn street_depth_is_the_road_below_the_horizon() {
        let scene = Scene { surfaces: vec![plane(Vector3::y(), 1.65)], texture_seed: 1 };
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 50.0, cy: 20.0 };
        let (depth, _) = scene.render(&k, &Pose::identity(), 100, 40);
        // Row r sees the road at depth f h / (r - cy).
        assert!((depth.get(30, 10) - 100.0 * 1.65 / 10.0).abs() < 1e-4);
        assert_eq!(*depth.get(10, 10), 0.0);
    }

    #[test]
    fn rigid_flow_lands_on_the_same_scene_point() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let scene = Scene::room(&mut rng);
        let k = Intrinsics { fx: 80.0, fy: 80.0, cx: 40.0, cy: 30.0 };
        let c2w_s = Pose::new(Vector3::new(0.2, 0.0, 0.1), Vector3::new(0.0, 0.05, 0.0));
        let (depth, _) = scene.render(&k, &Pose::identity(), 80, 60);
        let (depth_s, _) = scene.render(&k, &c2w_s, 80, 60);
        let flow = rigid_flow(&depth, &k, &k, &c2w_s.inverse());
        // Where the flow lands on an integer pixel, the source sees the same point.
        let (r, c) = (30usize, 40usize);
        let [du, dv] = *flow.get(r, c);
        let x = Point3::new((c as f64 - k.cx) / k.fx, (r as f64 - k.cy) / k.fy, 1.0) * *depth.get(r, c) as f64;
        let xs = c2w_s.inverse() * x;
        let (cs, rs) = ((c as f32 + du).round() as usize, (r as f32 + dv).round() as usize);
        assert!((depth_s.get(rs, cs) - xs.z as f32).abs() < 0.05 * xs.z as f32);
    }
}
