//! Change tracks: one per physical change over a flight, with a 3D centre fused over every
//! frame that saw it and an uncertainty.
//!
//! A frame's multi-view objects ([`crate::ObjectRegion`]) carry the world positions of their
//! seeds (features on the object's visible surface) and the height of the surface the object
//! stands on. One frame sees one side of an object, so the mean of its seeds lies on that
//! side, not at the centre (by half the object's depth). A track therefore keeps the seeds of
//! all its frames, from all the sides the flight saw, and estimates the centre from their
//! union: horizontally the middle of the seeds' robust extent (the `extent_quantile` and
//! `1 - extent_quantile` quantiles along east and north), vertically the middle between the
//! support height (median over frames) and the robust top of the seeds.
//!
//! The extent east and north is the robust range widened by `1 / (1 - 2 q)` (the share of a
//! uniform spread that range holds); up, it runs from the support to the seeds' robust top.
//!
//! `sigma_m` is the standard error of that estimate from the scatter of the per-frame
//! centres (each computed the same way from one frame's seeds), floored at `min_sigma_m`; a
//! track seen once reports a quarter of the largest extent of its seeds (floored too): one
//! side seen, the centre is known only to within the object's size.
//!
//! Association: an object joins the track whose fused centre is nearest to its own centre,
//! within `gate_m`; otherwise it starts a track. Several objects of one frame may join the
//! same track (one physical object split in two by the clustering). A caller that found an
//! object by looking for a known track (its seeds inside the track's box,
//! [`TrackEstimate::box_world_m`]) adds it with [`ChangeTracker::extend`].
//!
//! Units: world (the map's ENU frame) metres throughout.

use crate::{check, ChangeError};

/// Parameters of the [`ChangeTracker`].
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields, default))]
pub struct TrackConfig {
    /// An object joins the nearest track whose centre is within this distance, metres.
    pub gate_m: f64,
    /// Floor of a track's reported uncertainty, metres.
    pub min_sigma_m: f64,
    /// Quantile that bounds a track's robust extent (and `1 - q` the other side), in
    /// [0, 0.5).
    pub extent_quantile: f64,
    /// Seeds kept per track (the oldest frames' are dropped first).
    pub max_points: usize,
    /// Tracks kept (the least recently seen is forgotten first).
    pub max_tracks: usize,
    /// A track seen in at least this many frames is looked for in later frames that did not
    /// find it by clustering (0: never).
    pub redetect_min_frames: u32,
    /// Seeds that must lie inside the track's box (widened by `redetect_margin_m`) for such a
    /// frame to count as seeing it.
    pub redetect_min_seeds: usize,
    /// Margin added to the track's box on every side for that test, metres.
    pub redetect_margin_m: f64,
    /// A region of an established track (`redetect_min_frames`) is boxed by the image of the
    /// track's 3D box rather than by this frame's seeds alone (used by the pipeline).
    pub boxes_from_tracks: bool,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            gate_m: 0.5,
            min_sigma_m: 0.01,
            extent_quantile: 0.1,
            max_points: 4096,
            max_tracks: 256,
            redetect_min_frames: 2,
            redetect_min_seeds: 3,
            redetect_margin_m: 0.05,
            boxes_from_tracks: true,
        }
    }
}

impl TrackConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ChangeError> {
        check::positive("TrackConfig::gate_m", self.gate_m)?;
        check::non_negative("TrackConfig::min_sigma_m", self.min_sigma_m)?;
        check::non_negative("TrackConfig::redetect_margin_m", self.redetect_margin_m)?;
        if !(0.0..0.5).contains(&self.extent_quantile) {
            return Err(check::invalid(
                "TrackConfig::extent_quantile",
                self.extent_quantile,
                "must be in [0, 0.5)",
            ));
        }
        check::at_least_one("TrackConfig::redetect_min_seeds", self.redetect_min_seeds)?;
        check::at_least_one("TrackConfig::max_points", self.max_points)?;
        check::at_least_one("TrackConfig::max_tracks", self.max_tracks)
    }
}

/// What one frame saw of one object.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Seeds of the object, world metres (non-finite ones are ignored).
    pub seeds_world_m: &'a [[f64; 3]],
    /// Height of the surface under the object, world metres.
    pub support_height_m: f64,
}

/// A track's current estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackEstimate {
    /// Track id, unique over the tracker's life.
    pub track_id: u32,
    /// Fused centre of the object, world ENU metres.
    pub position_enu_m: [f64; 3],
    /// Its uncertainty (standard error, one sigma, isotropic), metres.
    pub sigma_m: f64,
    /// Robust extent of the seeds (east, north, up down to the support), metres.
    pub extent_m: [f64; 3],
    /// Frames that saw the object.
    pub frames_observed: u32,
    /// First and last frame that saw it (the caller's frame numbers).
    pub first_frame: u32,
    /// Last frame that saw it.
    pub last_frame: u32,
}

#[derive(Debug, Clone)]
struct TrackState {
    /// Seeds of every frame, oldest first, with the frame number each came from.
    points: Vec<([f64; 3], u32)>,
    /// Per-frame centres, for the scatter.
    frame_centres: Vec<[f64; 3]>,
    /// Per-frame support heights.
    supports: Vec<f64>,
    estimate: TrackEstimate,
}

/// The change tracks of one flight (see the module docs).
#[derive(Debug, Clone)]
pub struct ChangeTracker {
    cfg: TrackConfig,
    tracks: Vec<TrackState>,
    next_id: u32,
}

impl ChangeTracker {
    /// An empty tracker; errors on an invalid config.
    pub fn new(cfg: TrackConfig) -> Result<Self, ChangeError> {
        cfg.validate()?;
        Ok(ChangeTracker {
            cfg,
            tracks: Vec::new(),
            next_id: 0,
        })
    }

    /// Adds frame `frame`'s objects; returns, per object, the id of the track it joined or
    /// started (`None` for an object with no finite seed).
    pub fn observe(&mut self, frame: u32, objects: &[Observation<'_>]) -> Vec<Option<u32>> {
        // Decide every object's track against the estimates before this frame, then update.
        let mut joins: Vec<Option<(usize, [f64; 3])>> = Vec::with_capacity(objects.len());
        for o in objects {
            let seeds: Vec<[f64; 3]> = finite_points(o.seeds_world_m);
            let Some(centre) = centre_of(&seeds, &[o.support_height_m], self.cfg.extent_quantile)
            else {
                joins.push(None);
                continue;
            };
            let nearest = self
                .tracks
                .iter()
                .enumerate()
                .map(|(i, t)| (i, distance(&t.estimate.position_enu_m, &centre)))
                .filter(|(_, d)| *d <= self.cfg.gate_m)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let index = match nearest {
                Some((i, _)) => i,
                None => self.start_track(frame),
            };
            joins.push(Some((index, centre)));
        }
        let mut touched: Vec<usize> = Vec::new();
        for (o, join) in objects.iter().zip(&joins) {
            let Some((index, centre)) = join else {
                continue;
            };
            if let Some(t) = self.tracks.get_mut(*index) {
                t.add(frame, o, *centre);
            }
            if !touched.contains(index) {
                touched.push(*index);
            }
        }
        for &i in &touched {
            if let Some(t) = self.tracks.get_mut(i) {
                t.close_frame(frame, &self.cfg);
            }
        }
        let ids: Vec<Option<u32>> = joins
            .iter()
            .map(|j| j.and_then(|(i, _)| self.tracks.get(i).map(|t| t.estimate.track_id)))
            .collect();
        self.forget_oldest();
        ids
    }

    /// Adds frame `frame`'s observation of an object to track `track_id` directly (an object
    /// found by looking for the track rather than by association); false when the track is
    /// not kept, was already updated by `frame`, or the observation has no finite seed.
    pub fn extend(&mut self, track_id: u32, frame: u32, object: &Observation<'_>) -> bool {
        let seeds = finite_points(object.seeds_world_m);
        let Some(centre) = centre_of(&seeds, &[object.support_height_m], self.cfg.extent_quantile)
        else {
            return false;
        };
        let cfg = self.cfg.clone();
        match self
            .tracks
            .iter_mut()
            .find(|t| t.estimate.track_id == track_id)
        {
            Some(t) if t.estimate.frames_observed == 0 || t.estimate.last_frame != frame => {
                t.add(frame, object, centre);
                t.close_frame(frame, &cfg);
                true
            }
            _ => false,
        }
    }

    /// Its parameters.
    pub fn config(&self) -> &TrackConfig {
        &self.cfg
    }

    /// The current estimate of track `track_id`, if it is still kept.
    pub fn get(&self, track_id: u32) -> Option<&TrackEstimate> {
        self.tracks
            .iter()
            .map(|t| &t.estimate)
            .find(|e| e.track_id == track_id)
    }

    /// Every kept track, in the order they were started.
    pub fn tracks(&self) -> impl Iterator<Item = &TrackEstimate> {
        self.tracks.iter().map(|t| &t.estimate)
    }

    fn start_track(&mut self, frame: u32) -> usize {
        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1);
        self.tracks.push(TrackState {
            points: Vec::new(),
            frame_centres: Vec::new(),
            supports: Vec::new(),
            estimate: TrackEstimate {
                track_id: id,
                position_enu_m: [f64::NAN; 3],
                sigma_m: f64::NAN,
                extent_m: [0.0; 3],
                frames_observed: 0,
                first_frame: frame,
                last_frame: frame,
            },
        });
        self.tracks.len() - 1
    }

    fn forget_oldest(&mut self) {
        while self.tracks.len() > self.cfg.max_tracks {
            let oldest = self
                .tracks
                .iter()
                .enumerate()
                .min_by_key(|(_, t)| t.estimate.last_frame)
                .map(|(i, _)| i);
            match oldest {
                Some(i) => {
                    self.tracks.remove(i);
                }
                None => break,
            }
        }
    }
}

impl TrackState {
    /// One object's seeds, support and centre of `frame` (the estimate is refreshed by
    /// [`TrackState::close_frame`]).
    fn add(&mut self, frame: u32, o: &Observation<'_>, centre: [f64; 3]) {
        self.points.extend(
            finite_points(o.seeds_world_m)
                .into_iter()
                .map(|p| (p, frame)),
        );
        if o.support_height_m.is_finite() {
            self.supports.push(o.support_height_m);
        }
        self.frame_centres.push(centre);
    }

    /// Counts `frame` as observed, drops the oldest seeds beyond the cap, refreshes the
    /// estimate.
    fn close_frame(&mut self, frame: u32, cfg: &TrackConfig) {
        let excess = self.points.len().saturating_sub(cfg.max_points);
        self.points.drain(..excess);
        self.estimate.frames_observed += 1;
        self.estimate.last_frame = frame;
        refresh(self, cfg);
    }
}

impl TrackEstimate {
    /// The object's world-axis-aligned box, ENU metres: `(low corner, high corner)`, from
    /// the support up (the centre +- half the extent).
    pub fn box_world_m(&self) -> ([f64; 3], [f64; 3]) {
        let p = self.position_enu_m;
        let e = self.extent_m;
        (
            std::array::from_fn(|k| p[k] - e[k] / 2.0),
            std::array::from_fn(|k| p[k] + e[k] / 2.0),
        )
    }
}

fn finite_points(points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    points
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect()
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// Quantile `q` of `values` (sorted in place), linear between ranks.
fn quantile(values: &mut [f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (values.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let a = *values.get(lo)?;
    let b = values.get(lo + 1).copied().unwrap_or(a);
    Some(a + (b - a) * pos.fract())
}

/// Robust `[low, high]` of one coordinate of `points`.
fn robust_range(points: &[[f64; 3]], axis: usize, q: f64) -> Option<(f64, f64)> {
    let mut v: Vec<f64> = points.iter().map(|p| p[axis]).collect();
    let lo = quantile(&mut v, q)?;
    let hi = quantile(&mut v, 1.0 - q)?;
    Some((lo, hi))
}

/// The centre estimate of the module docs from seeds and support heights (the median of the
/// finite ones; without one, the seeds' own robust bottom).
fn centre_of(points: &[[f64; 3]], supports: &[f64], q: f64) -> Option<[f64; 3]> {
    let (e0, e1) = robust_range(points, 0, q)?;
    let (n0, n1) = robust_range(points, 1, q)?;
    let (u0, u1) = robust_range(points, 2, q)?;
    let mut s: Vec<f64> = supports.iter().copied().filter(|v| v.is_finite()).collect();
    let bottom = quantile(&mut s, 0.5).map_or(u0, |g| g.min(u1));
    Some([(e0 + e1) / 2.0, (n0 + n1) / 2.0, (bottom + u1) / 2.0])
}

fn refresh(t: &mut TrackState, cfg: &TrackConfig) {
    let points: Vec<[f64; 3]> = t.points.iter().map(|(p, _)| *p).collect();
    let Some(centre) = centre_of(&points, &t.supports, cfg.extent_quantile) else {
        return;
    };
    let q = cfg.extent_quantile;
    // Seeds spread over the faces: the q..1-q range of a uniform spread is 1 - 2q of its
    // width, so the horizontal extents are widened back by that factor.
    let extent = |axis: usize| {
        robust_range(&points, axis, q).map_or(0.0, |(a, b)| (b - a) / (1.0 - 2.0 * q))
    };
    let mut supports: Vec<f64> = t.supports.clone();
    let bottom = quantile(&mut supports, 0.5);
    let top = robust_range(&points, 2, q).map(|(_, hi)| hi);
    let up = match (bottom, top) {
        (Some(b), Some(h)) => (h - b).max(0.0),
        _ => extent(2),
    };
    t.estimate.extent_m = [extent(0), extent(1), up];
    let n = t.frame_centres.len();
    let sigma = if n >= 2 {
        let mean: [f64; 3] =
            std::array::from_fn(|k| t.frame_centres.iter().map(|c| c[k]).sum::<f64>() / n as f64);
        let var = t
            .frame_centres
            .iter()
            .map(|c| distance(c, &mean).powi(2))
            .sum::<f64>()
            / (n - 1) as f64;
        (var / n as f64).sqrt()
    } else {
        t.estimate.extent_m.iter().fold(0.0f64, |a, &b| a.max(b)) / 4.0
    };
    t.estimate.position_enu_m = centre;
    t.estimate.sigma_m = sigma.max(cfg.min_sigma_m);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Seeds on the faces of an axis-aligned box that a camera at `from` (a direction) sees:
    /// a grid on each face whose outward normal points towards the camera.
    fn visible_faces(centre: [f64; 3], size: [f64; 3], from: [f64; 3]) -> Vec<[f64; 3]> {
        let mut out = Vec::new();
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                if from[axis] * sign <= 0.0 || axis == 2 && sign < 0.0 {
                    continue;
                }
                let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
                for i in 0..5 {
                    for j in 0..5 {
                        let mut p = centre;
                        p[axis] += sign * size[axis] / 2.0;
                        p[a] += (f64::from(i) / 4.0 - 0.5) * size[a];
                        p[b] += (f64::from(j) / 4.0 - 0.5) * size[b];
                        out.push(p);
                    }
                }
            }
        }
        out
    }

    #[test]
    fn one_side_is_biased_and_several_sides_find_the_centre() {
        let centre = [1.0, -2.0, 0.2];
        let size = [0.4, 0.4, 0.4];
        let mut tracker = ChangeTracker::new(TrackConfig::default()).expect("config");
        let front = visible_faces(centre, size, [1.0, 0.0, 1.0]);
        let ids = tracker.observe(
            0,
            &[Observation {
                seeds_world_m: &front,
                support_height_m: 0.0,
            }],
        );
        let id = ids[0].expect("a track");
        let once = tracker.get(id).expect("kept").clone();
        // Seen from +x only: the east coordinate is pulled towards the +x face.
        assert!(once.position_enu_m[0] > centre[0] + 0.03, "{once:?}");
        assert!(
            once.sigma_m >= 0.1 - 1e-9,
            "one view: sigma from the size, {once:?}"
        );
        for (frame, from) in [
            (1, [-1.0, 0.0, 1.0]),
            (2, [0.0, 1.0, 1.0]),
            (3, [0.0, -1.0, 1.0]),
        ] {
            let seeds = visible_faces(centre, size, from);
            let got = tracker.observe(
                frame,
                &[Observation {
                    seeds_world_m: &seeds,
                    support_height_m: 0.0,
                }],
            );
            assert_eq!(got, vec![Some(id)], "frame {frame} joins the same track");
        }
        let fused = tracker.get(id).expect("kept");
        assert_eq!(fused.frames_observed, 4);
        assert_eq!((fused.first_frame, fused.last_frame), (0, 3));
        assert!(distance(&fused.position_enu_m, &centre) < 0.02, "{fused:?}");
        assert!(fused.sigma_m < once.sigma_m, "{fused:?}");
        assert!((fused.extent_m[2] - 0.4).abs() < 0.05, "{fused:?}");
    }

    #[test]
    fn distant_objects_get_their_own_tracks_and_bad_input_is_ignored() {
        let mut tracker = ChangeTracker::new(TrackConfig::default()).expect("config");
        let a = visible_faces([0.0, 0.0, 0.2], [0.4; 3], [1.0, 1.0, 1.0]);
        let b = visible_faces([3.0, 0.0, 0.2], [0.4; 3], [1.0, 1.0, 1.0]);
        let nan = [[f64::NAN, 0.0, 0.0]];
        let ids = tracker.observe(
            5,
            &[
                Observation {
                    seeds_world_m: &a,
                    support_height_m: 0.0,
                },
                Observation {
                    seeds_world_m: &b,
                    support_height_m: f64::NAN,
                },
                Observation {
                    seeds_world_m: &nan,
                    support_height_m: 0.0,
                },
            ],
        );
        assert!(
            ids[0].is_some() && ids[1].is_some() && ids[0] != ids[1],
            "{ids:?}"
        );
        assert_eq!(ids[2], None);
        assert_eq!(tracker.tracks().count(), 2);
        let eb = tracker.get(ids[1].expect("b")).expect("kept");
        assert!(eb.position_enu_m.iter().all(|v| v.is_finite()), "{eb:?}");
    }

    #[test]
    fn the_least_recently_seen_track_is_forgotten_first() {
        let cfg = TrackConfig {
            max_tracks: 2,
            ..TrackConfig::default()
        };
        let mut tracker = ChangeTracker::new(cfg).expect("config");
        let at = |x: f64| visible_faces([x, 0.0, 0.2], [0.3; 3], [0.0, 0.0, 1.0]);
        let (p0, p1, p2) = (at(0.0), at(5.0), at(10.0));
        let obs = |p: &[[f64; 3]]| -> Vec<[f64; 3]> { p.to_vec() };
        let first = tracker.observe(
            0,
            &[Observation {
                seeds_world_m: &obs(&p0),
                support_height_m: 0.0,
            }],
        )[0];
        tracker.observe(
            1,
            &[Observation {
                seeds_world_m: &obs(&p1),
                support_height_m: 0.0,
            }],
        );
        tracker.observe(
            2,
            &[Observation {
                seeds_world_m: &obs(&p2),
                support_height_m: 0.0,
            }],
        );
        assert_eq!(tracker.tracks().count(), 2);
        assert!(tracker.get(first.expect("id")).is_none());
    }

    #[test]
    fn a_track_is_extended_once_per_frame_and_keeps_its_box() {
        let centre = [2.0, 1.0, 0.15];
        let size = [0.3; 3];
        let mut tracker = ChangeTracker::new(TrackConfig::default()).expect("config");
        let a = visible_faces(centre, size, [1.0, -1.0, 1.0]);
        let id = tracker.observe(
            0,
            &[Observation {
                seeds_world_m: &a,
                support_height_m: 0.0,
            }],
        )[0]
        .expect("a track");
        let (lo, hi) = tracker.get(id).expect("kept").box_world_m();
        assert!(lo[2].abs() < 1e-9, "the box starts at the support: {lo:?}");
        assert!((hi[2] - 0.3).abs() < 0.02, "{hi:?}");
        let b = visible_faces(centre, size, [-1.0, 1.0, 1.0]);
        let obs = Observation {
            seeds_world_m: &b,
            support_height_m: 0.0,
        };
        assert!(tracker.extend(id, 1, &obs));
        assert!(!tracker.extend(id, 1, &obs), "frame 1 is counted once");
        assert!(!tracker.extend(id + 1, 2, &obs), "no such track");
        let e = tracker.get(id).expect("kept");
        assert_eq!((e.frames_observed, e.last_frame), (2, 1));
        assert!(distance(&e.position_enu_m, &centre) < 0.02, "{e:?}");
    }

    #[test]
    fn invalid_configs_are_named() {
        for (cfg, field) in [
            (
                TrackConfig {
                    gate_m: 0.0,
                    ..TrackConfig::default()
                },
                "gate_m",
            ),
            (
                TrackConfig {
                    min_sigma_m: f64::NAN,
                    ..TrackConfig::default()
                },
                "min_sigma_m",
            ),
            (
                TrackConfig {
                    extent_quantile: 0.5,
                    ..TrackConfig::default()
                },
                "extent_quantile",
            ),
            (
                TrackConfig {
                    max_points: 0,
                    ..TrackConfig::default()
                },
                "max_points",
            ),
            (
                TrackConfig {
                    max_tracks: 0,
                    ..TrackConfig::default()
                },
                "max_tracks",
            ),
            (
                TrackConfig {
                    redetect_min_seeds: 0,
                    ..TrackConfig::default()
                },
                "redetect_min_seeds",
            ),
            (
                TrackConfig {
                    redetect_margin_m: -0.1,
                    ..TrackConfig::default()
                },
                "redetect_margin_m",
            ),
        ] {
            let err = ChangeTracker::new(cfg).expect_err("invalid");
            assert!(err.to_string().contains(field), "{err}");
        }
    }
}
