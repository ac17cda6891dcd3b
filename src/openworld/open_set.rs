//! Pseudo-classes without a given M: the online clusterer of `cluster.m: auto`.
//!
//! A robot does not know how many new actions it will meet, and it meets them one at a time.
//! This clusterer opens a pseudo-class only when novel frames form a group that persists and
//! lies far from every open one, with "far" measured in units of the known classes' own
//! spread (see [`OpenSetClusterer`]).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Settings of the automatic-M clusterer (`cluster.open` in the runtime config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenConfig {
    /// The joining radius in units of the known classes' spread: a novel frame joins the
    /// nearest pseudo-class when its whitened distance to the centroid is at most `radius`
    /// times the spread (the 90th percentile of the validation frames' whitened distance to
    /// their own class mean, measured at calibration).
    pub radius: f64,
    /// Novel frames that must lie within the radius of their common mean before a
    /// pseudo-class opens, so that a single odd frame, or a short burst, opens nothing.
    pub min_support: usize,
    /// Novel frames a frame that joined no pseudo-class waits for a group before it is
    /// forgotten (counted in novel frames, so a pause between actions does not age it).
    pub horizon: usize,
    /// Two pseudo-classes whose centroids come closer than `merge` × the radius become one;
    /// the older id survives and the younger one is never published again.
    pub merge: f64,
    /// Pseudo-classes open at most; opening one more first merges the closest pair.
    pub max_classes: usize,
    /// A group opens a pseudo-class only when its mean lies farther than `known_margin` × the
    /// radius from every known class mean: a run of false alarms of a known action gathers
    /// near that action's mean, a new action does not.
    pub known_margin: f64,
    /// A pseudo-class that no frame joined for this many novel frames closes (its id is
    /// never reused); 0 = pseudo-classes never close.
    pub ttl: u64,
}

impl Default for OpenConfig {
    fn default() -> Self {
        OpenConfig {
            radius: 1.0,
            min_support: 30,
            horizon: 300,
            merge: 0.5,
            max_classes: 16,
            known_margin: 1.2,
            ttl: 0,
        }
    }
}

impl OpenConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(format!(
                "cluster.open.radius must be > 0, got {}",
                self.radius
            ));
        }
        if self.min_support < 2 {
            return Err("cluster.open.min_support must be >= 2".into());
        }
        if self.horizon < self.min_support {
            return Err(format!(
                "cluster.open.horizon ({}) must be >= min_support ({})",
                self.horizon, self.min_support
            ));
        }
        if !(0.0..1.0).contains(&self.merge) {
            return Err(format!(
                "cluster.open.merge must be in [0, 1), got {}",
                self.merge
            ));
        }
        if !(self.known_margin.is_finite() && self.known_margin >= 0.0) {
            return Err(format!(
                "cluster.open.known_margin must be >= 0, got {}",
                self.known_margin
            ));
        }
        if self.max_classes < 1 {
            return Err("cluster.open.max_classes must be >= 1".into());
        }
        Ok(())
    }
}

/// One open pseudo-class.
#[derive(Clone, Debug, PartialEq)]
struct Class {
    id: usize,
    centroid: Vec<f32>,
    /// Frames it holds (capped at `max_weight` for the learning rate, not here).
    count: u64,
    /// Novel-frame count at its last join.
    last: u64,
    /// Novel-frame count at its opening.
    opened: u64,
}

/// What happened to the pseudo-classes over a stream (for reports and `/diagnostics`).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct OpenStats {
    /// Pseudo-classes opened so far (= the next id).
    pub opened: usize,
    /// Pseudo-classes merged into an older one.
    pub merged: usize,
    /// Pseudo-classes closed for lack of frames (`ttl`).
    pub closed: usize,
    /// Novel frames that joined no pseudo-class (published with pseudo-class −1).
    pub ungrouped: u64,
    /// Pending frames forgotten after `horizon` novel frames without a group.
    pub forgotten: u64,
    /// Groups not opened because they lay near a known class mean (`known_margin`).
    pub near_known: u64,
}

/// Online clustering of novel frames with M found as it goes (DP-means in the manner of
/// Kulis & Jordan 2012, made streaming and guarded against outliers).
///
/// Every distance is Euclidean in the space whitened by the known classes' shared covariance,
/// where one unit is one standard deviation of a known class; the radius `r` is
/// `radius × spread`, the spread being how far the known classes' own frames lie from their
/// class means. A novel feature `z`:
/// 1. **joins** the nearest pseudo-class when it lies within `r` of its centroid; the centroid
///    moves towards it by `1 / min(count, max_weight)`, and if it then comes within
///    `merge × r` of another centroid the two **merge** (the older id survives);
/// 2. otherwise it is **pending**: published as novel without a pseudo-class (−1) and kept for
///    `horizon` novel frames. When at least `min_support` pending features lie within `r` of
///    their mean (found as those within `√2 r` of the newest one, the distance two frames of
///    one class lie apart, then refined once around their mean), and that mean lies farther
///    than `known_margin × r` from every known class mean, they **open** a new pseudo-class
///    at that mean and leave the pending set;
/// 3. a pseudo-class that no feature joined for `ttl` novel frames **closes**.
///
/// Ids are opened in order and never reused, so an id once published keeps meaning the same
/// group; a merge or a close only stops an id from being published. Memory is bounded by
/// `horizon + max_classes` features.
#[derive(Clone, Debug)]
pub struct OpenSetClusterer {
    cfg: OpenConfig,
    dim: usize,
    /// Joining radius `r` in whitened units.
    r: f64,
    max_weight: u64,
    classes: Vec<Class>,
    /// Whitened known class means `[K, dim]`.
    known: Vec<f32>,
    /// (novel-frame index, whitened feature).
    pending: VecDeque<(u64, Vec<f32>)>,
    /// Novel frames seen.
    t: u64,
    stats: OpenStats,
}

fn dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn mean_of<'a>(dim: usize, xs: impl Iterator<Item = &'a [f32]>) -> Vec<f32> {
    let mut sum = vec![0f64; dim];
    let mut n = 0usize;
    for x in xs {
        for (s, &v) in sum.iter_mut().zip(x) {
            *s += v as f64;
        }
        n += 1;
    }
    sum.iter().map(|s| (s / n.max(1) as f64) as f32).collect()
}

impl OpenSetClusterer {
    /// A clusterer for `dim`-dimensional whitened features whose known classes have the given
    /// whitened means (`known`, `[K, dim]`, may be empty) and `spread` (whitened distance, see
    /// [`OpenConfig::radius`]); `max_weight` caps the sample count in the centroid update as
    /// in [`super::ClusterConfig::max_weight`].
    pub fn new(
        cfg: &OpenConfig,
        dim: usize,
        known: &[f32],
        spread: f64,
        max_weight: usize,
    ) -> Self {
        let spread = if spread.is_finite() && spread > 0.0 {
            spread
        } else {
            1.0
        };
        OpenSetClusterer {
            r: cfg.radius * spread,
            cfg: cfg.clone(),
            dim: dim.max(1),
            max_weight: max_weight.max(1) as u64,
            classes: Vec::new(),
            known: if known.len().is_multiple_of(dim.max(1)) {
                known.to_vec()
            } else {
                Vec::new()
            },
            pending: VecDeque::new(),
            t: 0,
            stats: OpenStats::default(),
        }
    }

    /// The joining radius in whitened units.
    pub fn radius(&self) -> f64 {
        self.r
    }

    /// Pseudo-classes open now.
    pub fn open(&self) -> usize {
        self.classes.len()
    }

    /// Ids of the pseudo-classes open now, in opening order.
    pub fn open_ids(&self) -> Vec<usize> {
        self.classes.iter().map(|c| c.id).collect()
    }

    /// Counters over the stream so far.
    pub fn stats(&self) -> &OpenStats {
        &self.stats
    }

    /// Features waiting for a group.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Pseudo-class of one whitened novel feature, `None` while it belongs to no group.
    pub fn assign(&mut self, z: &[f32]) -> Option<usize> {
        self.t += 1;
        self.close_idle();
        let mut best: Option<(usize, f64)> = None;
        for (i, c) in self.classes.iter().enumerate() {
            let d = dist(z, &c.centroid);
            if best.is_none_or(|(_, b)| d < b) {
                best = Some((i, d));
            }
        }
        if let Some((i, d)) = best {
            if d <= self.r {
                let id = self.classes[i].id;
                self.join(i, z);
                return Some(id);
            }
        }
        self.pending.push_back((self.t, z.to_vec()));
        while self
            .pending
            .front()
            .is_some_and(|(t, _)| self.t - t >= self.cfg.horizon as u64)
        {
            self.pending.pop_front();
            self.stats.forgotten += 1;
        }
        match self.try_open(z) {
            Some(id) => Some(id),
            None => {
                self.stats.ungrouped += 1;
                None
            }
        }
    }

    fn join(&mut self, i: usize, z: &[f32]) {
        let c = &mut self.classes[i];
        c.count += 1;
        c.last = self.t;
        let lr = 1.0 / c.count.min(self.max_weight) as f32;
        for (m, &v) in c.centroid.iter_mut().zip(z) {
            *m += lr * (v - *m);
        }
        self.merge_near(i);
    }

    /// Merges class `i` with the nearest other class when they are closer than `merge × r`.
    fn merge_near(&mut self, i: usize) {
        let limit = self.cfg.merge * self.r;
        let near = self
            .classes
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(j, c)| (j, dist(&c.centroid, &self.classes[i].centroid)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((j, d)) = near {
            if d < limit {
                self.merge_pair(i, j);
            }
        }
    }

    /// Folds the younger of classes `a` and `b` into the older one.
    fn merge_pair(&mut self, a: usize, b: usize) {
        let (keep, drop) = if self.classes[a].id < self.classes[b].id {
            (a, b)
        } else {
            (b, a)
        };
        let gone = self.classes[drop].clone();
        let k = &mut self.classes[keep];
        let (na, nb) = (k.count as f64, gone.count as f64);
        for (m, &v) in k.centroid.iter_mut().zip(&gone.centroid) {
            *m = ((*m as f64 * na + v as f64 * nb) / (na + nb)) as f32;
        }
        k.count += gone.count;
        k.last = k.last.max(gone.last);
        tracing::debug!(kept = k.id, merged = gone.id, "pseudo-classes merged");
        self.classes.remove(drop);
        self.stats.merged += 1;
    }

    fn close_idle(&mut self) {
        if self.cfg.ttl == 0 {
            return;
        }
        let (t, ttl) = (self.t, self.cfg.ttl);
        let before = self.classes.len();
        self.classes.retain(|c| {
            let idle = t - c.last.max(c.opened);
            if idle > ttl {
                tracing::debug!(id = c.id, idle, "pseudo-class closed");
            }
            idle <= ttl
        });
        self.stats.closed += before - self.classes.len();
    }

    /// Opens a pseudo-class from the pending features around `z` when they are enough.
    fn try_open(&mut self, z: &[f32]) -> Option<usize> {
        let need = self.cfg.min_support;
        if self.pending.len() < need {
            return None;
        }
        let around = |c: &[f32], r: f64, pending: &VecDeque<(u64, Vec<f32>)>| -> Vec<usize> {
            pending
                .iter()
                .enumerate()
                .filter(|(_, (_, p))| dist(p, c) <= r)
                .map(|(i, _)| i)
                .collect()
        };
        // Two frames of one class lie about √2 times as far apart as a frame from its centre.
        let first = around(z, std::f64::consts::SQRT_2 * self.r, &self.pending);
        if first.len() < need {
            return None;
        }
        // One mean-shift step: the group is what lies within r of its own mean.
        let centre = mean_of(
            self.dim,
            first.iter().map(|&i| self.pending[i].1.as_slice()),
        );
        let members = around(&centre, self.r, &self.pending);
        if members.len() < need {
            return None;
        }
        let centroid = mean_of(
            self.dim,
            members.iter().map(|&i| self.pending[i].1.as_slice()),
        );
        let near_known = self
            .known
            .chunks_exact(self.dim)
            .any(|m| dist(m, &centroid) <= self.cfg.known_margin * self.r);
        if near_known {
            // Left pending: they age out, and a real new action nearby still gathers.
            self.stats.near_known += 1;
            return None;
        }
        if self.classes.len() >= self.cfg.max_classes {
            self.merge_closest();
        }
        let id = self.stats.opened;
        self.stats.opened += 1;
        // `members` is increasing; removing from the back keeps the other indices valid.
        for &i in members.iter().rev() {
            self.pending.remove(i);
        }
        tracing::debug!(
            id,
            support = members.len(),
            t = self.t,
            "pseudo-class opened"
        );
        self.classes.push(Class {
            id,
            centroid,
            count: members.len() as u64,
            last: self.t,
            opened: self.t,
        });
        let last = self.classes.len() - 1;
        self.merge_near(last);
        // The new group may have been folded into an older one: report where z went.
        let (i, _) = self
            .classes
            .iter()
            .enumerate()
            .map(|(i, c)| (i, dist(z, &c.centroid)))
            .min_by(|a, b| a.1.total_cmp(&b.1))?;
        Some(self.classes[i].id)
    }

    fn merge_closest(&mut self) {
        let mut best: Option<(usize, usize, f64)> = None;
        for a in 0..self.classes.len() {
            for b in (a + 1)..self.classes.len() {
                let d = dist(&self.classes[a].centroid, &self.classes[b].centroid);
                if best.is_none_or(|(_, _, x)| d < x) {
                    best = Some((a, b, d));
                }
            }
        }
        if let Some((a, b, _)) = best {
            self.merge_pair(a, b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    const DIM: usize = 16;

    /// A cloud whose points lie at about √DIM (the spread of a whitened known class) from its
    /// centre, along `axis` at `offset`.
    fn cloud(rng: &mut StdRng, axis: usize, offset: f32, n: usize) -> Vec<Vec<f32>> {
        let g = Normal::new(0.0f32, 1.0).unwrap();
        (0..n)
            .map(|_| {
                let mut x: Vec<f32> = (0..DIM).map(|_| g.sample(rng)).collect();
                x[axis] += offset;
                x
            })
            .collect()
    }

    fn spread() -> f64 {
        crate::novelty::chi_quantile(DIM, crate::novelty::SPREAD_QUANTILE)
    }

    #[test]
    fn segments_of_separated_actions_open_one_class_each_with_stable_ids() {
        let mut rng = StdRng::seed_from_u64(1);
        let mut c = OpenSetClusterer::new(&OpenConfig::default(), DIM, &[], spread(), 1000);
        // Three actions, each seen in segments of 60 frames, interleaved: 0 1 0 2 1 2 0.
        let mut ids: Vec<Vec<Option<usize>>> = vec![Vec::new(); 3];
        for &a in &[0usize, 1, 0, 2, 1, 2, 0] {
            for x in cloud(&mut rng, a, 14.0, 60) {
                ids[a].push(c.assign(&x));
            }
        }
        assert_eq!(c.open(), 3, "{:?}", c.stats());
        // Each action maps to one id once its class is open, and never changes it.
        let mut seen = Vec::new();
        for (a, v) in ids.iter().enumerate() {
            let first = v.iter().position(Option::is_some).expect("never grouped");
            // Opening needs the support, so the first frames wait.
            assert!(
                first + 1 >= OpenConfig::default().min_support,
                "{a}: {first}"
            );
            let id = v[first].unwrap();
            let after = &v[first..];
            // About the radius's 90 % join; the rest wait ungrouped, none goes elsewhere.
            let stable = after.iter().filter(|x| **x == Some(id)).count();
            let ungrouped = after.iter().filter(|x| x.is_none()).count();
            assert!(
                stable as f64 >= 0.8 * after.len() as f64 && stable + ungrouped == after.len(),
                "action {a}: {stable}/{} frames on id {id}, {ungrouped} ungrouped",
                after.len()
            );
            seen.push(id);
        }
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 3, "two actions share an id");
        assert_eq!(c.stats().merged, 0);
    }

    #[test]
    fn scattered_outliers_open_nothing() {
        let mut rng = StdRng::seed_from_u64(2);
        let mut c = OpenSetClusterer::new(&OpenConfig::default(), DIM, &[], spread(), 1000);
        // Single odd frames, each far from the others (one per direction and sign).
        for i in 0..400 {
            let axis = i % DIM;
            let sign = if (i / DIM).is_multiple_of(2) {
                1.0
            } else {
                -1.0
            };
            let x = &cloud(
                &mut rng,
                axis,
                sign * (20.0 + (i / (2 * DIM)) as f32 * 15.0),
                1,
            )[0];
            assert_eq!(c.assign(x), None, "frame {i} opened a class");
        }
        assert_eq!(c.open(), 0);
        assert!(c.pending() <= OpenConfig::default().horizon);
        assert!(c.stats().forgotten > 0);
    }

    #[test]
    fn a_burst_shorter_than_the_support_opens_nothing_but_a_held_action_does() {
        let cfg = OpenConfig::default();
        let mut rng = StdRng::seed_from_u64(3);
        let mut c = OpenSetClusterer::new(&cfg, DIM, &[], spread(), 1000);
        for x in cloud(&mut rng, 0, 14.0, cfg.min_support - 5) {
            assert_eq!(c.assign(&x), None);
        }
        // The burst is forgotten after the horizon of unrelated scattered frames ...
        for i in 0..cfg.horizon {
            let x = &cloud(&mut rng, 1 + i % (DIM - 1), 40.0 + i as f32, 1)[0];
            c.assign(x);
        }
        assert_eq!(c.open(), 0);
        // ... and a sustained action opens a class.
        let got: Vec<Option<usize>> = cloud(&mut rng, 0, 14.0, 3 * cfg.min_support)
            .iter()
            .map(|x| c.assign(x))
            .collect();
        assert_eq!(c.open(), 1);
        assert!(got.last().unwrap().is_some());
    }

    #[test]
    fn one_cloud_is_one_class_even_when_long() {
        let mut rng = StdRng::seed_from_u64(4);
        let mut c = OpenSetClusterer::new(&OpenConfig::default(), DIM, &[], spread(), 1000);
        let got: Vec<Option<usize>> = cloud(&mut rng, 3, 12.0, 3000)
            .iter()
            .map(|x| c.assign(x))
            .collect();
        assert_eq!(c.open(), 1, "{:?}", c.stats());
        // The radius is the known classes' 90th percentile: about that share joins.
        let grouped = got.iter().filter(|x| x.is_some()).count();
        assert!(grouped as f64 > 0.85 * got.len() as f64, "{grouped}");
    }

    #[test]
    fn more_novel_classes_than_a_usual_m_and_imbalanced() {
        let mut rng = StdRng::seed_from_u64(5);
        let mut c = OpenSetClusterer::new(&OpenConfig::default(), DIM, &[], spread(), 1000);
        // Eight actions, one of them 20 times as frequent as the rarest.
        for a in 0..8 {
            let n = if a == 0 { 1200 } else { 60 };
            for x in cloud(&mut rng, a, 14.0, n) {
                c.assign(&x);
            }
        }
        assert_eq!(c.open(), 8, "{:?}", c.stats());
    }

    #[test]
    fn classes_that_drift_together_merge_and_the_older_id_survives() {
        let cfg = OpenConfig::default();
        let mut rng = StdRng::seed_from_u64(6);
        let mut c = OpenSetClusterer::new(&cfg, DIM, &[], spread(), 20);
        for x in cloud(&mut rng, 0, 14.0, 100) {
            c.assign(&x);
        }
        for x in cloud(&mut rng, 1, 14.0, 100) {
            c.assign(&x);
        }
        assert_eq!(c.open_ids(), vec![0, 1]);
        // The second action slowly turns into the first: its centroid follows it.
        for step in 0..=40 {
            let t = step as f32 / 40.0;
            for mut x in cloud(&mut rng, 1, 0.0, 25) {
                x[0] += 14.0 * t;
                x[1] += 14.0 * (1.0 - t);
                c.assign(&x);
            }
        }
        assert_eq!(c.open_ids(), vec![0], "{:?}", c.stats());
        assert_eq!(c.stats().merged, 1);
        // Id 1 is never published again; the merged group answers to 0.
        let got: Vec<Option<usize>> = cloud(&mut rng, 0, 14.0, 50)
            .iter()
            .map(|x| c.assign(x))
            .collect();
        assert!(got.iter().all(|g| g.is_none() || *g == Some(0)), "{got:?}");
        assert!(got.iter().filter(|g| g.is_some()).count() >= 40, "{got:?}");
    }

    #[test]
    fn an_idle_class_closes_after_its_ttl_and_its_id_is_not_reused() {
        let cfg = OpenConfig {
            ttl: 200,
            ..OpenConfig::default()
        };
        let mut rng = StdRng::seed_from_u64(7);
        let mut c = OpenSetClusterer::new(&cfg, DIM, &[], spread(), 1000);
        for x in cloud(&mut rng, 0, 14.0, 100) {
            c.assign(&x);
        }
        for x in cloud(&mut rng, 1, 14.0, 300) {
            c.assign(&x);
        }
        assert_eq!(c.open_ids(), vec![1]);
        assert_eq!(c.stats().closed, 1);
        // Action 0 comes back: a new id, not 0 again.
        let got: Vec<Option<usize>> = cloud(&mut rng, 0, 14.0, 100)
            .iter()
            .map(|x| c.assign(x))
            .collect();
        assert_eq!(got.last().copied().flatten(), Some(2));
    }

    #[test]
    fn false_alarms_of_a_known_action_open_nothing() {
        let mut rng = StdRng::seed_from_u64(8);
        // A known class centred at 14 on axis 0; a long run of its frames, shifted a little as
        // false alarms are, comes in as novel.
        let mut known = vec![0f32; DIM];
        known[0] = 14.0;
        let mut c = OpenSetClusterer::new(&OpenConfig::default(), DIM, &known, spread(), 1000);
        for mut x in cloud(&mut rng, 0, 14.0, 400) {
            x[2] += 2.0;
            assert_eq!(c.assign(&x), None);
        }
        assert_eq!(c.open(), 0);
        assert!(c.stats().near_known > 0);
        // A new action away from it still opens.
        for x in cloud(&mut rng, 5, 14.0, 100) {
            c.assign(&x);
        }
        assert_eq!(c.open(), 1);
    }

    #[test]
    fn bad_settings_are_named() {
        for (cfg, key) in [
            (
                OpenConfig {
                    radius: 0.0,
                    ..OpenConfig::default()
                },
                "radius",
            ),
            (
                OpenConfig {
                    min_support: 1,
                    ..OpenConfig::default()
                },
                "min_support",
            ),
            (
                OpenConfig {
                    horizon: 3,
                    ..OpenConfig::default()
                },
                "horizon",
            ),
            (
                OpenConfig {
                    merge: 1.0,
                    ..OpenConfig::default()
                },
                "merge",
            ),
        ] {
            let e = cfg.validate().unwrap_err();
            assert!(e.contains(key), "{e}");
        }
    }
}
