//! Backbone inputs from a host pyramid, padded to the fixed row counts of
//! a graph variant (models/IO.md, "Row padding").

use nalgebra::{Point3, Vector3};
use thiserror::Error;
use zerobp_core::registration::pyramid::{PaddedIndices, Pyramid};

use crate::graphs::Input;

/// Why a pyramid does not fit a variant.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum PaddingError {
    /// A stage has more real points than the variant's fixed rows.
    #[error("pyramid stage sizes {real:?} exceed the fixed sizes {fixed:?}")]
    TooLarge { real: [usize; 3], fixed: [usize; 3] },
    /// The pyramid does not have 3 stages with pooling and upsampling lists.
    #[error("the pyramid needs 3 stages with pooling/upsampling lists, has {stages}")]
    Stages { stages: usize },
    /// Normals and stage-0 points differ in count.
    #[error("{normals} normals for {points} stage-0 points")]
    Normals { points: usize, normals: usize },
}

/// The eleven backbone inputs, row-major, padded.
#[derive(Debug, Clone, PartialEq)]
pub struct BackboneInputs {
    pub points: [Vec<f32>; 3],
    pub normals0: Vec<f32>,
    pub neigh: [Vec<i64>; 3],
    pub pool1: Vec<i64>,
    pub pool2: Vec<i64>,
    pub up0: Vec<i64>,
    pub up1: Vec<i64>,
    /// Real rows per stage.
    pub real: [usize; 3],
}

impl BackboneInputs {
    /// Named graph inputs (IO.md order).
    pub fn into_inputs(self) -> Vec<(&'static str, Input)> {
        let [p0, p1, p2] = self.points;
        let [n0, n1, n2] = self.neigh;
        vec![
            ("points0", Input::F32(p0)),
            ("points1", Input::F32(p1)),
            ("points2", Input::F32(p2)),
            ("normals0", Input::F32(self.normals0)),
            ("neigh0", Input::I64(n0)),
            ("neigh1", Input::I64(n1)),
            ("neigh2", Input::I64(n2)),
            ("pool1", Input::I64(self.pool1)),
            ("pool2", Input::I64(self.pool2)),
            ("up0", Input::I64(self.up0)),
            ("up1", Input::I64(self.up1)),
        ]
    }
}

/// `list` (rows index a set whose real size is `list.pad`) padded to
/// `rows` rows, with every pad entry and every padding row = `fixed_pad`.
pub fn pad_indices(list: &PaddedIndices, rows: usize, fixed_pad: usize) -> Vec<i64> {
    let mut out = Vec::with_capacity(rows * list.width);
    out.extend(list.data.iter().map(|&i| if i == list.pad { fixed_pad as i64 } else { i64::from(i) }));
    out.resize(rows * list.width, fixed_pad as i64);
    out
}

fn pad_points(points: &[Point3<f64>], centre: &Point3<f64>, diameter_m: f64, rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * 3);
    for p in points {
        let q = (p - centre) / diameter_m;
        out.extend([q.x as f32, q.y as f32, q.z as f32]);
    }
    out.resize(rows * 3, 0.0);
    out
}

/// Mean of the real stage-0 points: the centre `c` of IO.md.
pub fn centre_of(points: &[Point3<f64>]) -> Point3<f64> {
    Point3::from(points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / points.len().max(1) as f64)
}

/// The backbone inputs of `pyramid` (stage 0 normals `normals0`) for a part
/// of diameter `diameter_m`, centred on `centre`, padded to `fixed`.
pub fn backbone_inputs(
    pyramid: &Pyramid,
    normals0: &[Vector3<f64>],
    centre: &Point3<f64>,
    diameter_m: f64,
    fixed: [usize; 3],
) -> Result<BackboneInputs, PaddingError> {
    let st = &pyramid.stages;
    if st.len() != 3 {
        return Err(PaddingError::Stages { stages: st.len() });
    }
    let (Some(pool1), Some(pool2), Some(up0), Some(up1)) =
        (&st[0].pooling, &st[1].pooling, &st[0].upsampling, &st[1].upsampling)
    else {
        return Err(PaddingError::Stages { stages: st.len() });
    };
    let real = [st[0].points.len(), st[1].points.len(), st[2].points.len()];
    if real.iter().zip(&fixed).any(|(r, f)| r > f) {
        return Err(PaddingError::TooLarge { real, fixed });
    }
    if normals0.len() != real[0] {
        return Err(PaddingError::Normals { points: real[0], normals: normals0.len() });
    }
    let [n0, n1, n2] = fixed;
    let mut normals = Vec::with_capacity(n0 * 3);
    for n in normals0 {
        normals.extend([n.x as f32, n.y as f32, n.z as f32]);
    }
    normals.resize(n0 * 3, 0.0);
    Ok(BackboneInputs {
        points: [
            pad_points(&st[0].points, centre, diameter_m, n0),
            pad_points(&st[1].points, centre, diameter_m, n1),
            pad_points(&st[2].points, centre, diameter_m, n2),
        ],
        normals0: normals,
        neigh: [
            pad_indices(&st[0].neighbours, n0, n0),
            pad_indices(&st[1].neighbours, n1, n1),
            pad_indices(&st[2].neighbours, n2, n2),
        ],
        pool1: pad_indices(pool1, n1, n0),
        pool2: pad_indices(pool2, n2, n1),
        up0: pad_indices(up0, n0, n1),
        up1: pad_indices(up1, n1, n2),
        real,
    })
}

/// Unit directions padded to `rows` with (0, 0, 1).
pub fn pad_directions(dirs: &[Vector3<f64>], rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * 3);
    for v in dirs {
        out.extend([v.x as f32, v.y as f32, v.z as f32]);
    }
    while out.len() < rows * 3 {
        out.extend([0.0, 0.0, 1.0]);
    }
    out
}

/// 1 for the first `real` rows, 0 for the rest.
pub fn valid_mask(real: usize, rows: usize) -> Vec<f32> {
    (0..rows).map(|i| if i < real { 1.0 } else { 0.0 }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pad_entries_and_rows_become_the_fixed_size() {
        let list = PaddedIndices { rows: 2, width: 3, pad: 2, data: vec![0, 1, 2, 1, 2, 2] };
        assert_eq!(pad_indices(&list, 3, 7), vec![0, 1, 7, 1, 7, 7, 7, 7, 7]);
        assert_eq!(pad_directions(&[Vector3::x()], 2), vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(valid_mask(1, 3), vec![1.0, 0.0, 0.0]);
    }
}
