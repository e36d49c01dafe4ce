//! Test support: loading the golden reference cases copied under `tests/data/golden/`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use flowdepth::camera::{Intrinsics, Pose};
use flowdepth::grid::{FlowField, Grid, RgbImage, ScalarMap};
use nalgebra::{Matrix3, Matrix4};
use serde_json::Value;

pub const CASES: [&str; 3] = ["case1_kitti_forward", "case2_indoor_sideways", "case3_kitti_wrong_pose"];

pub fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

/// `relative` under `../shared/data` (the larger data beside the checkout), or `None`,
/// saying that the test is skipped, where it is absent.
pub fn shared_data(relative: &str) -> Option<PathBuf> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data").join(relative);
    if path.exists() {
        Some(path)
    } else {
        println!("skipped: {} is absent (shared data not available here)", path.display());
        None
    }
}

pub struct GoldenCase {
    pub dir: PathBuf,
    pub camera: Value,
    pub result: Value,
    pub width: usize,
    pub height: usize,
}

impl GoldenCase {
    pub fn load(name: &str) -> GoldenCase {
        let dir = data_dir().join("golden").join(name);
        let read_json = |f: &str| -> Value { serde_json::from_slice(&std::fs::read(dir.join(f)).unwrap()).unwrap() };
        let camera = read_json("camera.json");
        let result = read_json("result.json");
        let width = camera["width"].as_u64().unwrap() as usize;
        let height = camera["height"].as_u64().unwrap() as usize;
        GoldenCase { dir, camera, result, width, height }
    }

    fn f32s(&self, file: &str) -> Vec<f32> {
        std::fs::read(self.dir.join(file))
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    pub fn map(&self, file: &str) -> ScalarMap {
        Grid::from_vec(self.width, self.height, self.f32s(file)).unwrap()
    }

    pub fn flow(&self) -> FlowField {
        let v = self.f32s("flow.f32");
        Grid::from_vec(self.width, self.height, v.chunks_exact(2).map(|c| [c[0], c[1]]).collect()).unwrap()
    }

    pub fn image(&self, file: &str) -> RgbImage {
        let b = std::fs::read(self.dir.join(file)).unwrap();
        Grid::from_vec(self.width, self.height, b.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()).unwrap()
    }

    pub fn mask(&self) -> Grid<u8> {
        Grid::from_vec(self.width, self.height, std::fs::read(self.dir.join("mask.u8")).unwrap()).unwrap()
    }

    pub fn intrinsics(&self, key: &str) -> Intrinsics {
        let k = matrix3(&self.camera[key]);
        Intrinsics { fx: k[(0, 0)], fy: k[(1, 1)], cx: k[(0, 2)], cy: k[(1, 2)] }
    }

    pub fn pose(&self, v: &Value) -> Pose {
        flowdepth::camera::pose_from_rows(&rows4(v), "golden").unwrap()
    }

    pub fn window_c2w(&self) -> Vec<Pose> {
        self.camera["window_c2w"].as_array().unwrap().iter().map(|v| self.pose(v)).collect()
    }

    pub fn sigma(&self) -> f64 {
        self.camera["sigma"].as_f64().unwrap()
    }
}

pub fn rows4(v: &Value) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| v[r][c].as_f64().unwrap()))
}

pub fn matrix3(v: &Value) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| v[r][c].as_f64().unwrap())
}

pub fn matrix4(v: &Value) -> Matrix4<f64> {
    Matrix4::from_fn(|r, c| v[r][c].as_f64().unwrap())
}
