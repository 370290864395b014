//! The method's tunables, in one place with their defaults.
//!
//! Every threshold, budget and voxel fraction the pipeline uses is a field
//! here, documented where it is defined. `zerobp estimate --print-params`
//! prints the defaults as TOML and `--params FILE` (or the daemon's
//! `[estimator] params`) overrides any subset of them, so an experiment
//! needs no rebuild. Unknown keys are errors: a misspelt key never silently
//! leaves the default in place.

use serde::{Deserialize, Serialize};
use zerobp_core::frame::bin::BinParams;
use zerobp_core::frame::segment::SegmentParams;
pub use zerobp_core::geometry::twins::LooseTest;
use zerobp_core::geometry::twins::TwinSearch;
use zerobp_core::registration::pac::PacParams;

/// Everything the pipeline can be tuned by.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineParams {
    /// Bin localisation.
    pub bin: BinParams,
    /// Region growing and boundary splits.
    pub segment: SegmentParams,
    /// The handcrafted PAC matcher (FPFH backend).
    pub pac: PacParams,
    /// How many registrations a frame gets, and on how many threads.
    pub budget: Budget,
    /// The second registration pass: merges, remainders, splits.
    pub second_pass: SecondPass,
    /// Near-symmetric twins: found when a part is prepared (cached in the
    /// store; searched at load when these settings differ), settled per pose.
    pub twins: Twins,
    /// Verification and duplicate suppression.
    pub verify: Verify,
    pub pick_first: PickFirst,
    /// Reuse across cycles ([`crate::recall`]).
    pub reuse: Reuse,
    /// The learned backend's host side, for parts that run it.
    pub learned: zerobp_learned::LearnedParams,
}

/// How many registrations a frame gets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Budget {
    /// Segments registered in the first pass (largest first).
    pub max_instances: usize,
    /// Further registrations of the second pass (0 = first pass only).
    pub max_second_pass: usize,
    /// Registration threads (either backend; the learned one's graph
    /// sessions are each behind a mutex). 0 = one, the
    /// caller resolves "one per core".
    pub threads: usize,
    /// The smallest segment worth registering, as a fraction of the part's
    /// projected bounding square (diameter²) at the bin floor's depth.
    pub min_segment_frac: f64,
}

impl Default for Budget {
    fn default() -> Self {
        Self { max_instances: 12, max_second_pass: 6, threads: 1, min_segment_frac: 0.02 }
    }
}

impl Budget {
    /// `max_instances` first-pass segments and half as many second-pass
    /// registrations (the daemon's `cycle.max_instances`).
    pub fn for_instances(max_instances: usize) -> Self {
        Self { max_instances, max_second_pass: max_instances.div_ceil(2), ..Self::default() }
    }
}

/// The second pass repairs the segmentation with the first pass's poses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SecondPass {
    /// Only poses scoring at least this explain other segments.
    pub believable_score: f64,
    /// A pixel is explained by a pose within this fraction of the diameter
    /// of the posed model surface.
    pub explain_tol_frac: f64,
    /// Segments whose centroid is farther than this many diameters from a
    /// pose are not its fragments.
    pub reach_diameters: f64,
    /// Every n-th pixel of a candidate fragment is probed.
    pub fragment_probe_stride: usize,
    /// A segment is a pose's fragment when at least this share of its
    /// probed pixels is explained.
    pub fragment_share: f64,
    /// What a pose leaves of its own segment is registered when a connected
    /// piece holds at least this share of the pixels the pose explains…
    pub remainder_share: f64,
    /// …and at least this many pixels.
    pub remainder_min_pixels: usize,
    /// A first-pass pose scoring below this failed: its segment is split at
    /// its boundaries.
    pub failed_score: f64,
    /// The largest pieces of such a split that are registered.
    pub pieces_per_split: usize,
    /// A failed segment that does not split at its boundaries gives one
    /// piece instead: its pixels within this fraction of the diameter of
    /// its top ([`crate::passes::top_crop`]; 0 = none). Chosen on the dev
    /// suite among 0.3–0.7 (BENCHMARKS.md, session 14).
    pub top_crop_frac: f64,
    /// After the passes, this many crops at the top of the segments' pixels
    /// that no believable pose explains are registered
    /// ([`crate::passes::seed_crops`]; 0 = none); the pick-first cycle
    /// queues them once nothing picks from the segments. Chosen on the dev
    /// suite among 0–16 (BENCHMARKS.md, session 17)…
    pub seed_crops: usize,
    /// …each a ball of this fraction of the diameter around its seed.
    pub seed_crop_frac: f64,
}

impl Default for SecondPass {
    fn default() -> Self {
        Self {
            believable_score: 0.3,
            explain_tol_frac: 0.05,
            reach_diameters: 1.0,
            fragment_probe_stride: 4,
            fragment_share: 0.6,
            remainder_share: 0.2,
            remainder_min_pixels: 150,
            failed_score: 0.15,
            pieces_per_split: 2,
            top_crop_frac: 0.4,
            seed_crops: 12,
            seed_crop_frac: 0.5,
        }
    }
}

/// Near-symmetric twins: rotations that map most of the surface onto
/// itself without being symmetries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Twins {
    /// The loose tests of the search (a rotation passing any is a twin).
    pub loose: Vec<LooseTest>,
    /// Highest order of the cyclic groups searched.
    pub max_order: u32,
    /// Probe and reference samples of the loose tests.
    pub probe_points: usize,
    pub reference_points: usize,
    /// Turns about an axis continuous under a loose test only, every this
    /// many degrees, are twins too (0 = none).
    pub continuous_step_deg: f64,
    /// Agreement tolerance when a twin is judged: this fraction of the
    /// diameter, at least `judge_tol_min_m`.
    pub judge_tol_frac: f64,
    pub judge_tol_min_m: f64,
    /// When the pose agrees with the frame less than this at that tolerance
    /// (0 = never), it and its twins are judged at `coarse_tol_frac` of the
    /// diameter instead (at least `judge_tol_min_m`): a pose that settled a
    /// little off agrees with nothing at the fine tolerance, and neither do
    /// its twins, so the judge cannot see the half turn the frame speaks
    /// against (obj_04 in the closed-loop cell: 1.4 mm off a 139 mm part,
    /// the frame 80 : 1 for the truth). The fine tolerance stays for the
    /// rest: the flat of a D-shaft is told apart only there (the whole
    /// judge at 2 % of d: dev AR top-layer 0.693 → 0.702, but val detected
    /// 0.541 → 0.533, the D-shafts −0.09 and −0.14). This: dev 0.700, val
    /// detected 0.548, the cell's seeds 1–4 6 wrong picks against 14
    /// (BENCHMARKS.md, session 22).
    pub coarse_below: f64,
    pub coarse_tol_frac: f64,
    /// Model surface facing the camera within this cosine of the viewing
    /// ray is judged against the depth (0.34 ≈ 70°).
    pub judge_min_facing_cos: f64,
    /// Segment points probed when a twin is judged.
    pub judge_probe_points: usize,
    /// Each twin is settled by ICP on a voxel grid of this fraction of the
    /// diameter…
    pub icp_voxel_frac: f64,
    /// …with correspondences up to this fraction of the diameter.
    pub icp_correspondence_frac: f64,
    /// Rounds of the twin judge: a twin that wins has its own twins
    /// judged, up to this many rounds in all (1 = the pose's twins only,
    /// the default). 3 rounds gain on the dev suite (calibrated AR
    /// top-layer 0.615 → 0.636) but not on the validation suite (detected
    /// +0.009, calibrated −0.002, the top estimate wrong in one or two more
    /// images), give the closed-loop cell more wrong picks than good ones
    /// are worth (fresh seeds 5–6: 1 more good, 2 more wrong) and cost
    /// 1.15× the CPU; not adopted (BENCHMARKS.md, session 15).
    pub resolve_rounds: usize,
    /// A cycle does not send a pose whose best distinct twin, judged on
    /// the same pixels, agrees within this share of the pose's agreement
    /// (0 = send it): the view cannot tell the two rotations apart, and a
    /// part placed turned is a wrong pick. The next best pick is taken.
    /// 0.05 was chosen over 0.1 on the closed-loop cell's seeds 1 and 2
    /// (BENCHMARKS.md, session 14). Only the pick-first cycle (the
    /// default) applies it to what it sends; `estimate` lists every pose,
    /// ranked by [`Twins::ambiguous_factor`].
    pub pick_margin: f64,
    /// The full-frame passes (`estimate`, the full-frame cycle) multiply
    /// the score of a pose the cycle would not send (above) by this, best
    /// first until the best is one it would: a pose that a twin fits as
    /// well and no pixel tells from it is a coin toss between the two, and
    /// its score says so. 1 = scores as verified.
    pub ambiguous_factor: f64,
    /// …counting only twins that place the part at least this fraction of
    /// the diameter from the pose ([`crate::passes::pose_distance`]; the
    /// closed-loop judge's tolerance).
    pub pick_distinct_frac: f64,
    /// …unless the pixels that tell the two apart speak for the pose
    /// ([`crate::passes::TwinEvidence`]: measured points on one surface
    /// and off the other, and pixels the camera sees through where only
    /// the other places surface): at least `evidence_min` of them, and
    /// this many times as many as speak for the twin — nearly unanimous.
    /// 10 was chosen over 3 on the closed-loop cell's seeds 1 and 2 (3
    /// sent one more wrong pose, a roll 31° off; BENCHMARKS.md, session
    /// 18).
    pub pick_evidence_ratio: f64,
    /// The fewest pixels that speak for one of two twins before they
    /// decide between them (0 = they never do: the whole-surface
    /// agreement alone decides, as in sessions 12–17).
    pub evidence_min: usize,
    /// A measured point speaks for one of the two when it lies within the
    /// judge's tolerance of its surface and farther than this many times
    /// the tolerance from the other's.
    pub evidence_apart: f64,
    /// When a registration's twins are judged, one agreeing within this
    /// share of the best replaces it when the pixels that tell the two
    /// apart speak for it `resolve_evidence_ratio` times as often (0 = the
    /// best whole-surface agreement wins). Dev suite, calibrated bin:
    /// AR top-layer 0.686 → 0.693 at 0.05 and ratio 3 (ratio 10: 0.688).
    pub resolve_evidence_margin: f64,
    pub resolve_evidence_ratio: f64,
    /// After a registration's twins are judged on its segment, judge them
    /// once more on the pose's own footprint — the measured points where
    /// its surface projects, within this fraction of the diameter of the
    /// surface's depth there — and settle the winner by ICP on its
    /// footprint (0 = never, the default;
    /// [`crate::passes::settle_on_footprint`]). A segment that holds part
    /// of a neighbour, or only part of the part, pulls the twins' ICP and
    /// hides the pixels that tell them apart; the footprint holds what the
    /// pose itself claims. Measured at 0.1 and 4 twins, not adopted: dev
    /// (bin detected) AR top-layer 0.732 → 0.759 and pick precision 0.983
    /// → 1.000, but val detected 0.594 → 0.585 (calibrated 0.602 → 0.635),
    /// and the closed-loop cell's seeds 1–2 gave 164 good picks and 7
    /// wrong against 153 and 3 (BENCHMARKS.md, session 30).
    pub footprint_band_frac: f64,
    /// …judging there only this many twins (0 = all), those that verify
    /// best against the frame before they are settled.
    pub footprint_twins: usize,
}

impl Default for Twins {
    fn default() -> Self {
        // The search the model store caches at prepare time.
        let search = TwinSearch::default();
        Self {
            loose: search.loose,
            max_order: search.max_order,
            probe_points: search.probe_points,
            reference_points: search.reference_points,
            continuous_step_deg: search.continuous_step_deg,
            judge_tol_frac: 0.01,
            judge_tol_min_m: 0.001,
            coarse_below: 0.05,
            coarse_tol_frac: 0.02,
            judge_min_facing_cos: 0.34,
            judge_probe_points: 3000,
            icp_voxel_frac: 0.045,
            icp_correspondence_frac: 0.05,
            resolve_rounds: 1,
            pick_margin: 0.05,
            ambiguous_factor: 0.5,
            pick_distinct_frac: 0.1,
            pick_evidence_ratio: 10.0,
            evidence_min: 20,
            evidence_apart: 1.0,
            resolve_evidence_margin: 0.05,
            resolve_evidence_ratio: 3.0,
            footprint_band_frac: 0.0,
            footprint_twins: 4,
        }
    }
}

impl Twins {
    /// The search for the twins (the settings above the judge's).
    pub fn search(&self) -> TwinSearch {
        TwinSearch {
            loose: self.loose.clone(),
            max_order: self.max_order,
            probe_points: self.probe_points,
            reference_points: self.reference_points,
            continuous_step_deg: self.continuous_step_deg,
        }
    }
}

/// Verification against the depth, and duplicate suppression.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Verify {
    /// Agreement tolerance: this fraction of the diameter, at least
    /// `tol_min_m`.
    pub tol_frac: f64,
    pub tol_min_m: f64,
    /// Two poses closer than this fraction of the diameter…
    pub duplicate_translation_frac: f64,
    /// …and this rotation (radians, symmetry-aware) are one instance.
    pub duplicate_rotation_rad: f64,
    /// A pose verifying below this score is searched around
    /// ([`crate::passes::rescue`]): turned in the image plane and about the
    /// part's principal axes, the most promising turns settled by ICP
    /// (0 = never).
    pub rescue_below: f64,
    /// Turns settled by ICP in that search (of 14): the coarse pass…
    pub rescue_starts: usize,
    /// …and the fine pass, for those agreeing best after the coarse one.
    pub rescue_fine: usize,
    /// A pose found by that search scores its verification times this: of
    /// many turns one may fit by chance (on the dev suite 35 of 41 searched
    /// poses verifying at 0.4 or better were right, far from what a pick
    /// needs), so a searched pose counts as an estimate (AR, the second
    /// pass), ranks below a registered one, and is picked (`pick.min_score`
    /// 0.2) only when it verifies at 0.8 or better.
    pub rescue_discount: f64,
    /// A pose of the learned backend verifying below this score is
    /// registered again by the part's FPFH side, and the better verified of
    /// the two is kept (0 = only when the network gives no pose at all;
    /// parts on FPFH alone, or on the network pooled with FPFH
    /// (`[learned] pooled`), have no second opinion).
    pub second_opinion_below: f64,
}

impl Twins {
    /// The twin judge's agreement tolerance for a part of `diameter_m`.
    pub fn judge_tol_m(&self, diameter_m: f64) -> f64 {
        (self.judge_tol_frac * diameter_m).max(self.judge_tol_min_m)
    }

    /// The judge's coarse tolerance (`coarse_below`) for a part of
    /// `diameter_m`.
    pub fn coarse_tol_m(&self, diameter_m: f64) -> f64 {
        (self.coarse_tol_frac * diameter_m).max(self.judge_tol_min_m)
    }
}

impl Default for Verify {
    fn default() -> Self {
        Self {
            tol_frac: 0.02,
            tol_min_m: 0.002,
            duplicate_translation_frac: 0.1,
            duplicate_rotation_rad: 0.5,
            rescue_below: 0.3,
            rescue_starts: 14,
            rescue_fine: 4,
            rescue_discount: 0.25,
            second_opinion_below: 0.3,
        }
    }
}

impl Verify {
    /// The agreement tolerance for a part of `diameter_m`.
    pub fn tol_m(&self, diameter_m: f64) -> f64 {
        (self.tol_frac * diameter_m).max(self.tol_min_m)
    }
}

/// Settings of the pick-first cycle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PickFirst {
    /// Register in pickability order and stop at the bound (true), or
    /// register every segment first (false: the full-frame cycle).
    pub enabled: bool,
    /// Segments registered between two bound checks (fixed, so that the
    /// result does not depend on the thread count).
    pub wave: usize,
    /// A grasp point may lie this far above a segment's highest measured
    /// point (pose error, the cup's first contact).
    pub height_allowance_m: f64,
    /// Weights of the prior: height over the floor (per bin depth),
    /// exposed share of the outline, size (per the part's expected pixels,
    /// capped at 1), distance to the walls (per part diameter, capped at 1).
    pub prior_height: f64,
    pub prior_exposure: f64,
    pub prior_size: f64,
    pub prior_walls: f64,
    /// The score a waiting segment's pose is taken to reach at best in the
    /// rank bound ([`zerobp_core::grasp::rank_bound`]). At 1 the bound
    /// holds for every pose, and a found pick (scores of right poses lie
    /// between 0.2 and 0.9) stops the cycle only when it lies well above
    /// every waiting segment; below 1 the cycle answers sooner, trusting
    /// that no waiting pose verifies better than this.
    pub waiting_score: f64,
}

impl Default for PickFirst {
    fn default() -> Self {
        Self {
            enabled: true,
            wave: 2,
            height_allowance_m: 0.005,
            prior_height: 1.0,
            prior_exposure: 0.5,
            prior_size: 0.25,
            prior_walls: 0.25,
            waiting_score: 1.0,
        }
    }
}

/// When a remembered pose may be offered again.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Reuse {
    /// Remember the last cycle and re-verify its poses (true), or register
    /// every cycle from scratch (false).
    pub enabled: bool,
    /// A pixel changed when its depth moved by more than this (several σ
    /// of the sensor's noise).
    pub change_m: f64,
    /// A pose is reused while at most this share of its pixels changed
    /// (flying pixels at its edges, noise)…
    pub max_changed_share: f64,
    /// …and at least this share of them still has a depth. A lost depth is
    /// no evidence of change (a stereo sensor drops up to half of a face
    /// turned to it, anew at each capture), but a part that is gone leaves
    /// the floor or another part measured behind it, whose depth differs.
    pub min_valid_share: f64,
    /// Pixels of a pose remembered (every n-th of those it was registered
    /// on, kept where it explains them) and of a segment compared.
    pub pixel_stride: usize,
}

impl Default for Reuse {
    fn default() -> Self {
        Self { enabled: true, change_m: 0.002, max_changed_share: 0.05, min_valid_share: 0.3, pixel_stride: 2 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_what_the_struct_documents() {
        let p = PipelineParams::default();
        assert_eq!(p.budget.max_instances, 12);
        assert_eq!(p.second_pass.failed_score, 0.15);
        assert_eq!(p.twins.loose.len(), 3);
    }

    #[test]
    fn a_toml_file_overrides_only_what_it_names_and_rejects_typos() {
        let p: PipelineParams =
            toml::from_str("[second_pass]\nfailed_score = 0.2\n\n[pac]\ntop_k = 32\n").expect("partial file");
        assert_eq!((p.second_pass.failed_score, p.pac.top_k), (0.2, 32));
        let d = PipelineParams::default();
        assert_eq!((p.second_pass.believable_score, p.pac.hypotheses, &p.twins), (0.3, d.pac.hypotheses, &d.twins));
        let e = toml::from_str::<PipelineParams>("[second_pass]\nfailed_scor = 0.2\n").expect_err("typo");
        assert!(e.to_string().contains("failed_scor"), "{e}");
        let e = toml::from_str::<PipelineParams>("[pac]\ntopk = 3\n").expect_err("typo in a core struct");
        assert!(e.to_string().contains("topk"), "{e}");
        // What --print-params prints reads back as the same parameters.
        let text = toml::to_string(&d).expect("print");
        assert_eq!(toml::from_str::<PipelineParams>(&text).expect("read back"), d);
    }
}
