//! Reuse across cycles: what the last cycle verified, re-verified on this
//! cycle's depth.
//!
//! A pick changes a small part of the bin: the part leaves, its neighbours
//! may settle, the rest lies where it lay. A fixed camera sees that in the
//! depth itself, so a cycle remembers ([`Recall`]) the depth it measured and
//! every pose it kept, each with the pixels it explained. The next cycle
//! compares its own depth with the remembered one over those pixels
//! ([`recheck`]): a pose whose pixels kept their depth (within
//! [`Reuse::change_m`](crate::params::Reuse::change_m) at all but [`Reuse::max_changed_share`](crate::params::Reuse::max_changed_share) of them, and
//! still measured at [`Reuse::min_valid_share`](crate::params::Reuse::min_valid_share)) is verified again against
//! **this** cycle's depth — its score is recomputed from the new frame, not
//! carried over — and offered before any registration. A pose whose pixels
//! changed is not offered at all: its part moved, was covered or was
//! uncovered, and its segment is registered afresh. The pose the last pick
//! was made on is never offered again: if its pixels kept their depth, the
//! part is still there and the robot missed it — the pose was wrong or its
//! grasp does not hold — so it becomes a **missed** pose
//! ([`Recalled::missed`]), and no pose that places the part within the
//! pick judge's tolerance of it (0.1 d, `twins.pick_distinct_frac`) is sent
//! again while its pixels keep their depth, however it is found; a pose of
//! the same part farther from every missed one is another answer (the miss
//! may have been a twin) and is tried once in its turn. A miss that changed
//! the pile changes the pixels and clears the memory.
//!
//! Segments whose pixels did not change and that no recalled pose explains
//! gave no pose last time on the same depth: the pick-first cycle registers
//! them only when nothing else gives a pick ([`Recalled::unchanged`]).
//!
//! The camera must not move between the two captures (eye-to-hand): a moved
//! camera changes every pixel, and nothing is reused.

use zerobp_core::frame::depth::DepthFrame;
use zerobp_core::frame::verify::verify_pose;
use zerobp_core::geometry::camera::Intrinsics;
use zerobp_core::geometry::transform::Rigid3;

use crate::params::PipelineParams;
use crate::part::PartModel;
use crate::passes::explained;

/// One pose a cycle kept.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Remembered {
    pub camera_from_model: Rigid3,
    /// Its score in that cycle.
    pub score: f64,
    /// Score over the plain verification score (the registration's fit
    /// factor), applied to the new verification.
    pub fit: f64,
    /// The pixels the pose explained in that cycle's depth.
    pub pixels: Vec<u32>,
}

/// What a cycle leaves the next one: its depth and its kept poses
/// (serialisable, so a recorded cycle can be replayed with what it reused).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Recall {
    intrinsics: Intrinsics,
    depth_m: Vec<f32>,
    pub poses: Vec<Remembered>,
    /// The pose the cycle's pick was made on.
    pub sent: Option<Rigid3>,
    /// Poses sent before whose part was still there at a later capture
    /// (missed picks), with the pixels they explained then.
    #[serde(default)]
    pub missed: Vec<(Rigid3, Vec<u32>)>,
}

/// A [`Recall`] as builds before the missed-pick memory recorded it (the
/// black box's `recall.bin` of an older daemon): read as a recall that
/// remembers no missed pick, so old recordings still replay.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct RecallBeforeMisses {
    intrinsics: Intrinsics,
    depth_m: Vec<f32>,
    poses: Vec<Remembered>,
    sent: Option<Rigid3>,
}

impl From<RecallBeforeMisses> for Recall {
    fn from(r: RecallBeforeMisses) -> Self {
        Self { intrinsics: r.intrinsics, depth_m: r.depth_m, poses: r.poses, sent: r.sent, missed: Vec::new() }
    }
}

impl Recall {
    /// Remembers `df` and `poses` (camera_from_model, score, pixels of its
    /// part: a sample of those it was registered on, or those it explained
    /// last cycle); each pose keeps the ones it explains on `df`, so a pose
    /// reused cycle after cycle keeps its pixels rather than thinning them.
    ///
    /// `missed`: the missed picks this cycle was told of ([`Recalled::missed`]),
    /// kept while their pixels keep their depth.
    pub fn remember(
        df: &DepthFrame,
        poses: &[(Rigid3, f64, &[u32])],
        sent: Option<Rigid3>,
        missed: &[(Rigid3, Vec<u32>)],
        model: &PartModel,
        params: &PipelineParams,
    ) -> Self {
        let tol = params.verify.tol_m(model.diameter_m);
        let explain_tol = params.second_pass.explain_tol_frac * model.diameter_m;
        let poses = poses
            .iter()
            .map(|&(pose, score, pixels)| {
                let on = explained(df, pixels, &model.tree, &pose, explain_tol);
                let pixels = pixels.iter().zip(&on).filter(|&(_, &x)| x).map(|(&p, _)| p).collect();
                let plain = verify_pose(df, &model.points, &model.normals, &pose, tol).score;
                let fit = if plain > 0.0 { (score / plain).min(1.0) } else { 0.0 };
                Remembered { camera_from_model: pose, score, fit, pixels }
            })
            .collect();
        Self { intrinsics: df.intrinsics, depth_m: df.depth_m().to_vec(), poses, sent, missed: missed.to_vec() }
    }

    /// Whether `df` can be compared with this recall pixel by pixel: the
    /// same camera and image size.
    fn comparable(&self, df: &DepthFrame) -> bool {
        df.intrinsics == self.intrinsics && df.depth_m().len() == self.depth_m.len()
    }
}

/// What [`recheck`] found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recalled {
    /// Remembered poses whose pixels did not change, re-verified on the new
    /// depth: (camera_from_model, new score, their pixels).
    pub poses: Vec<(Rigid3, f64, Vec<u32>)>,
    /// Per segment of the new frame: its pixels kept their depth.
    pub unchanged: Vec<bool>,
    /// Poses sent by an earlier cycle whose pixels still keep their depth:
    /// the robot missed them, and no pose within 0.1 d of one is sent again.
    pub missed: Vec<(Rigid3, Vec<u32>)>,
}

/// Re-verifies `last`'s poses on `df` (see the module documentation) and
/// marks which of `segments` (pixel lists of `df`) did not change.
pub fn recheck(
    df: &DepthFrame,
    last: &Recall,
    segments: &[&[u32]],
    model: &PartModel,
    params: &PipelineParams,
) -> Recalled {
    let r = &params.reuse;
    if !last.comparable(df) {
        return Recalled { poses: Vec::new(), unchanged: vec![false; segments.len()], missed: Vec::new() };
    }
    let now = df.depth_m();
    // Whether pixel i's depth changed (None: missing in either capture).
    let changed = |i: usize| {
        let (a, b) = (last.depth_m[i], now[i]);
        (a > 0.0 && b > 0.0).then(|| ((a - b).abs() as f64) > r.change_m)
    };
    // (changed, compared, total) over pixels.
    let tally = |pixels: &[u32], stride: usize| {
        let (mut ch, mut both, mut n) = (0usize, 0usize, 0usize);
        for &i in pixels.iter().step_by(stride.max(1)) {
            n += 1;
            if let Some(c) = changed(i as usize) {
                both += 1;
                ch += usize::from(c);
            }
        }
        (ch, both, n)
    };
    let still = |(ch, both, n): (usize, usize, usize)| {
        n > 0 && both as f64 >= r.min_valid_share * n as f64 && ch as f64 <= r.max_changed_share * both as f64
    };
    let tol = params.verify.tol_m(model.diameter_m);
    let mut out = Recalled::default();
    for m in &last.poses {
        // The pick's pose was remembered as it was sent: the same value.
        let was_sent = last.sent == Some(m.camera_from_model);
        let t = tally(&m.pixels, 1);
        tracing::debug!(was_sent, changed = t.0, compared = t.1, pixels = t.2, score = m.score, "recalled pose");
        if was_sent && still(t) {
            out.missed.push((m.camera_from_model, m.pixels.clone()));
        }
        if was_sent || !still(t) {
            continue;
        }
        let v = verify_pose(df, &model.points, &model.normals, &m.camera_from_model, tol);
        out.poses.push((m.camera_from_model, v.score * m.fit, m.pixels.clone()));
    }
    for (pose, pixels) in &last.missed {
        if still(tally(pixels, 1)) {
            out.missed.push((*pose, pixels.clone()));
        }
    }
    out.unchanged = segments.iter().map(|s| still(tally(s, r.pixel_stride))).collect();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_from_before_the_missed_picks_still_reads() {
        let intrinsics = Intrinsics { width: 4, height: 2, fx: 10.0, fy: 10.0, cx: 2.0, cy: 1.0 };
        let pose = Rigid3::translation(0.01, 0.02, 0.5);
        let now = Recall {
            intrinsics,
            depth_m: vec![0.5; 8],
            poses: vec![Remembered { camera_from_model: pose, score: 0.7, fit: 0.9, pixels: vec![1, 2, 5] }],
            sent: Some(pose),
            missed: Vec::new(),
        };
        let bytes = postcard::to_stdvec(&now).expect("encodes");
        assert_eq!(postcard::from_bytes::<Recall>(&bytes).expect("decodes"), now);
        // The older layout is the same without the trailing list of missed
        // picks (an empty list is one byte, its length).
        assert_eq!(bytes.last(), Some(&0));
        let old = &bytes[..bytes.len() - 1];
        assert!(postcard::from_bytes::<Recall>(old).is_err(), "the older layout is not read as the new one");
        let read: Recall = postcard::from_bytes::<RecallBeforeMisses>(old).expect("the older layout").into();
        assert_eq!(read, now);
    }
}
