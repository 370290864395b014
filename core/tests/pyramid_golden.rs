//! The KPConv pyramid must be bit-for-bit what the Python training code
//! (`models/zerobp_pac/pyramid.py`) computes: the golden file holds an input
//! cloud and Python's stage points (f64 bit patterns) and index lists.
//! Regenerate with `python -m zerobp_pac.golden_pyramid` (in models/).
//! The file is compiled in (no file IO), so the test also runs under qemu.

use nalgebra::Point3;
use zerobp_core::registration::pyramid::{PaddedIndices, PyramidParams, build_pyramid};

const GOLDEN: &str = include_str!("../../models/golden/pyramid_golden.txt");

struct Lines<'a>(std::str::Lines<'a>);

impl<'a> Lines<'a> {
    fn next(&mut self) -> &'a str {
        self.0.next().expect("golden file ends early")
    }
    /// A header line `name a b ...`: returns the fields after the name.
    fn header(&mut self, name: &str) -> Vec<&'a str> {
        let line = self.next();
        let mut it = line.split_whitespace();
        assert_eq!(it.next(), Some(name), "expected a `{name}` line, got `{line}`");
        it.collect()
    }
    fn indices(&mut self, name: &str) -> Option<(usize, usize, Vec<u32>)> {
        let h = self.header(name);
        if h == ["none"] {
            return None;
        }
        let rows: usize = h[0].parse().expect("rows");
        let width: usize = h[1].parse().expect("width");
        let mut data = Vec::with_capacity(rows * width);
        for _ in 0..rows {
            let row: Vec<u32> = self.next().split_whitespace().map(|v| v.parse().expect("index")).collect();
            assert_eq!(row.len(), width);
            data.extend(row);
        }
        Some((rows, width, data))
    }
}

fn check(name: &str, stage: usize, got: Option<&PaddedIndices>, want: Option<(usize, usize, Vec<u32>)>) {
    match (got, want) {
        (None, None) => {}
        (Some(g), Some((rows, width, data))) => {
            assert_eq!((g.rows, g.width), (rows, width), "stage {stage} {name} shape");
            for r in 0..rows {
                assert_eq!(g.row(r), &data[r * width..(r + 1) * width], "stage {stage} {name} row {r}");
            }
        }
        (g, w) => panic!("stage {stage} {name}: rust has {} python has {}", g.is_some(), w.is_some()),
    }
}

#[test]
fn pyramid_matches_python_golden() {
    let mut lines = Lines(GOLDEN.lines());
    assert_eq!(lines.next(), "zerobp-pyramid-golden v1");
    let d_um: u64 = lines.header("diameter_um")[0].parse().expect("diameter");
    let diameter = d_um as f64 * 1e-6;
    let p = lines.header("params");
    let params = PyramidParams {
        first_voxel_frac: p[0].parse().expect("frac"),
        radius_factor: p[1].parse().expect("factor"),
        neighbour_limits: p[2..].iter().map(|v| v.parse().expect("limit")).collect(),
    };
    let n: usize = lines.header("points")[0].parse().expect("count");
    let points: Vec<Point3<f64>> = (0..n)
        .map(|_| {
            let c: Vec<f64> =
                lines.next().split_whitespace().map(|v| v.parse::<i64>().expect("µm") as f64 * 1e-6).collect();
            Point3::new(c[0], c[1], c[2])
        })
        .collect();
    let pyr = build_pyramid(&points, diameter, &params).expect("builds");
    assert_eq!(pyr.stages.len(), params.neighbour_limits.len());
    for (s, stage) in pyr.stages.iter().enumerate() {
        let h = lines.header("stage");
        assert_eq!(h[0].parse::<usize>().expect("stage"), s);
        let count: usize = h[1].parse().expect("count");
        assert_eq!(stage.points.len(), count, "stage {s} point count");
        for (i, p) in stage.points.iter().enumerate() {
            let want: Vec<u64> =
                lines.next().split_whitespace().map(|v| u64::from_str_radix(v, 16).expect("hex")).collect();
            let got = [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
            assert_eq!(got.as_slice(), want.as_slice(), "stage {s} point {i}: {p:?}");
        }
        check("neighbours", s, Some(&stage.neighbours), lines.indices("neighbours"));
        check("pooling", s, stage.pooling.as_ref(), lines.indices("pooling"));
        check("upsampling", s, stage.upsampling.as_ref(), lines.indices("upsampling"));
    }
}
