//! Bimacs-style recordings: a standing subject at a table, 12 body joints (right arm only in
//! the graph) and 14 object centres, in mm, camera frame (x right, y up, z = −depth), 15 fps.
//!
//! A recording is simulated once in a canonical frame in which the dominant hand is the
//! subject's right (at −x: the subject faces the camera). Two sequences come out of it: the
//! dominant hand's (as is) and the support hand's (the scene mirrored, x negated, the left arm
//! in the right-arm slots, left/right joint pairs swapped), exactly as the authors' processed
//! data stores the left hand. For a left-handed subject the physical scene is the mirror of the
//! canonical one, so its right-hand sequence is the support view and its left-hand sequence
//! the dominant view.

use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{
    add_joint_nuisance, add_object_nuisance, envelope, frames_of, jitter_labels, min_jerk,
    overlapped, uniform, Hand, SimFrame, SimObject, SimTake, SubjectParams, SynthConfig, TakeSpec,
    TaskInfo,
};
use crate::error::Result;
use crate::layout::BIMACS_OBJECTS;

type V3 = Vector3<f64>;

const FPS: f64 = 15.0;

/// How far the elbow swivels (rad) per radian of twist of a held tool.
const ELBOW_TWIST: f64 = 0.5;

// Action ids (layout order).
const IDLE: usize = 0;
const APPROACH: usize = 1;
const RETREAT: usize = 2;
const LIFT: usize = 3;
const PLACE: usize = 4;
const HOLD: usize = 5;
const POUR: usize = 6;
const CUT: usize = 7;
const HAMMER: usize = 8;
const SAW: usize = 9;
const STIR: usize = 10;
const SCREW: usize = 11;
const DRINK: usize = 12;
const WIPE: usize = 13;

// Object ids (node order after the joints).
const BOWL: usize = 0;
const KNIFE: usize = 1;
const SCREWDRIVER: usize = 2;
const BOARD: usize = 3;
const WHISK: usize = 4;
const HAMMER_O: usize = 5;
const BOTTLE: usize = 6;
const CUP: usize = 7;
const BANANA: usize = 8;
const CEREALS: usize = 9;
const SPONGE: usize = 10;
const WEDGE: usize = 11;
const SAW_O: usize = 12;
const HARDDRIVE: usize = 13;

/// Object heights in mm (the centre sits half of it above the table top).
const HEIGHT: [f64; 14] = [
    70.0, 25.0, 30.0, 20.0, 40.0, 35.0, 240.0, 100.0, 40.0, 280.0, 35.0, 50.0, 40.0, 25.0,
];

/// The nine tasks of the real data set. Wiping and the hard-drive task with screwing exist
/// only for the test subject (their actions are novel); pouring gains a drink there.
pub(crate) const TASKS: [TaskInfo; 9] = [
    TaskInfo {
        name: "cooking",
        test_only: false,
        has_novel_variant: false,
    },
    TaskInfo {
        name: "cooking_with_bowls",
        test_only: false,
        has_novel_variant: false,
    },
    TaskInfo {
        name: "pouring",
        test_only: false,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "wiping",
        test_only: true,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "cereals",
        test_only: false,
        has_novel_variant: false,
    },
    TaskInfo {
        name: "hard_drive",
        test_only: true,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "free_hard_drive",
        test_only: false,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "hammering",
        test_only: false,
        has_novel_variant: false,
    },
    TaskInfo {
        name: "sawing",
        test_only: false,
        has_novel_variant: false,
    },
];

/// A subject's way of moving: one draw per subject of every primitive's signature.
#[derive(Debug, Clone)]
struct Style {
    cut_f: f64,
    cut_a: f64,
    cut_dir: V3,
    hammer_f: f64,
    hammer_a: f64,
    saw_f: f64,
    saw_a: f64,
    saw_dir: V3,
    stir_f: f64,
    stir_r: f64,
    screw_f: f64,
    screw_a: f64,
    screw_sink: f64,
    wipe_f: f64,
    wipe_a: f64,
    pour_angle: f64,
    pour_f: f64,
    pour_h: f64,
    drink_angle: f64,
    lift_h: f64,
    sway_a: f64,
    sway_f: f64,
    tremor_a: f64,
    tremor_f: f64,
}

impl Style {
    fn draw(cfg: &SynthConfig, subject: &SubjectParams) -> Style {
        let o = cfg.overlap;
        let mut r = ChaCha8Rng::seed_from_u64(subject.style_seed);
        let mix_dir = |own: V3, other: V3| (own * (1.0 - 0.5 * o) + other * (0.5 * o)).normalize();
        let vertical = V3::new(0.0, 1.0, 0.0);
        let depth = V3::new(0.0, 0.0, 1.0);
        Style {
            cut_f: uniform(&mut r, overlapped([1.5, 2.5], [0.8, 1.5], o)),
            cut_a: uniform(&mut r, overlapped([40.0, 80.0], [100.0, 150.0], o)),
            cut_dir: mix_dir(vertical, depth),
            hammer_f: uniform(&mut r, overlapped([1.0, 2.0], [1.5, 2.5], o)),
            hammer_a: uniform(&mut r, overlapped([100.0, 200.0], [40.0, 80.0], o)),
            saw_f: uniform(&mut r, overlapped([0.8, 1.5], [1.5, 2.5], o)),
            saw_a: uniform(&mut r, overlapped([100.0, 150.0], [40.0, 80.0], o)),
            saw_dir: mix_dir(depth, vertical),
            stir_f: uniform(&mut r, overlapped([1.0, 2.0], [1.5, 3.0], o)),
            stir_r: uniform(&mut r, overlapped([30.0, 60.0], [10.0, 20.0], o)),
            // Novel classes keep their own ranges whatever the overlap: they must differ from
            // every known class by construction.
            screw_f: uniform(&mut r, [0.8, 1.5]),
            screw_a: uniform(&mut r, [60.0, 90.0]).to_radians(),
            screw_sink: uniform(&mut r, [15.0, 35.0]),
            wipe_f: uniform(&mut r, [0.5, 1.0]),
            wipe_a: uniform(&mut r, [80.0, 160.0]),
            pour_angle: uniform(&mut r, [0.9, 1.4]),
            pour_f: uniform(&mut r, [0.2, 0.5]),
            pour_h: uniform(&mut r, [200.0, 450.0]),
            drink_angle: uniform(&mut r, [0.8, 1.2]),
            lift_h: uniform(&mut r, [100.0, 250.0]),
            sway_a: uniform(&mut r, [3.0, 8.0]),
            sway_f: uniform(&mut r, [0.2, 0.5]),
            tremor_a: uniform(&mut r, [1.0, 3.0]),
            tremor_f: uniform(&mut r, [4.0, 8.0]),
        }
    }
}

/// Where objects rest over time: the initial layout plus every placement, by frame.
#[derive(Debug, Clone)]
struct Scene {
    initial: Vec<Option<V3>>,
    events: Vec<(usize, usize, V3)>,
}

impl Scene {
    fn at(&self, obj: usize, frame: usize) -> V3 {
        self.events
            .iter()
            .rfind(|e| e.1 == obj && e.0 <= frame)
            .map(|e| e.2)
            .or(self.initial[obj])
            .unwrap_or_else(V3::zeros)
    }
}

/// A held object: which one, its centre relative to the wrist at grasp time, its tilt (about
/// the depth axis: pour, drink) and its twist (about the vertical tool axis through the grip:
/// the forearm turning a screwdriver).
#[derive(Debug, Clone, Copy)]
struct Grip {
    obj: usize,
    offset: V3,
    tilt: f64,
    twist: f64,
}

/// One frame of a hand's plan: where the wrist should be and what it carries.
#[derive(Debug, Clone, Copy)]
struct HandFrame {
    wrist: V3,
    grip: Option<Grip>,
}

/// Geometry shared by both hands of a recording.
struct Geo {
    table_y: f64,
    rest: [V3; 2],
    mouth: V3,
}

/// Builds one hand's plan step by step, keeping position and grip continuous.
struct Track<'a> {
    frames: Vec<HandFrame>,
    labels: Vec<i32>,
    segments: Vec<(usize, usize, usize)>,
    pos: V3,
    grip: Option<Grip>,
    target_obj: Option<usize>,
    hand: usize,
    style: &'a Style,
    geo: &'a Geo,
    tempo: f64,
    rng: &'a mut ChaCha8Rng,
    scene: &'a mut Scene,
}

impl<'a> Track<'a> {
    fn now(&self) -> usize {
        self.frames.len()
    }

    fn n(&mut self, dur: [f64; 2]) -> usize {
        let d = uniform(self.rng, dur);
        frames_of(d, self.tempo, FPS)
    }

    fn push(&mut self, class: usize, wrists: Vec<V3>, tilts: Option<Vec<f64>>) {
        self.push_turned(class, wrists, tilts, None);
    }

    /// Like [`Track::push`], with a per-frame twist of the held object about the tool axis.
    fn push_turned(
        &mut self,
        class: usize,
        wrists: Vec<V3>,
        tilts: Option<Vec<f64>>,
        twists: Option<Vec<f64>>,
    ) {
        let start = self.now();
        for (i, w) in wrists.iter().enumerate() {
            let grip = self.grip.map(|mut g| {
                g.tilt = tilts.as_ref().map(|t| t[i]).unwrap_or(0.0);
                g.twist = twists.as_ref().map(|t| t[i]).unwrap_or(0.0);
                g
            });
            self.frames.push(HandFrame { wrist: *w, grip });
            self.labels.push(class as i32);
        }
        if let Some(last) = wrists.last() {
            self.pos = *last;
        }
        self.segments.push((class, start, self.now()));
    }

    /// Moves from the current position to `to` on a minimum-jerk path with a small lift
    /// in the middle (hands arc over the table rather than sliding along it).
    fn reach(&self, to: V3, n: usize, arc: f64) -> Vec<V3> {
        let from = self.pos;
        (0..n)
            .map(|i| {
                let t = (i + 1) as f64 / n as f64;
                from + (to - from) * min_jerk(t)
                    + V3::new(0.0, arc * (std::f64::consts::PI * t).sin(), 0.0)
            })
            .collect()
    }

    fn sway(&self, n: usize, amp: f64, freq: f64) -> Vec<V3> {
        let ph: f64 = self.frames.len() as f64 * 0.37 + self.hand as f64;
        (0..n)
            .map(|i| {
                let t = (self.now() + i) as f64 / FPS;
                let w = 2.0 * std::f64::consts::PI * freq;
                self.pos
                    + V3::new(
                        amp * (w * t + ph).sin(),
                        0.6 * amp * (1.3 * w * t).sin(),
                        0.4 * amp * (0.7 * w * t + 1.0).sin(),
                    )
            })
            .collect()
    }

    fn idle(&mut self, dur: [f64; 2]) {
        let n = self.n(dur);
        self.idle_frames(n);
    }

    fn idle_frames(&mut self, n: usize) {
        if n == 0 {
            return;
        }
        let w = self.sway(n, self.style.sway_a, self.style.sway_f);
        // Sway must not drift the plan: the next primitive starts from the rest point.
        let keep = self.pos;
        self.push(IDLE, w, None);
        self.pos = keep;
    }

    fn grasp_point(&self, obj: usize) -> V3 {
        // A screwdriver is gripped at its handle, behind its centre.
        let back = if obj == SCREWDRIVER { 70.0 } else { 50.0 };
        self.scene.at(obj, self.now()) + V3::new(0.0, (HEIGHT[obj] * 0.5).min(50.0) + 30.0, -back)
    }

    fn approach(&mut self, obj: usize) {
        let n = self.n([0.8, 1.4]);
        let to = self.grasp_point(obj)
            + V3::new(
                self.rng.random_range(-12.0..12.0),
                0.0,
                self.rng.random_range(-12.0..12.0),
            );
        let w = self.reach(to, n, 40.0);
        self.target_obj = Some(obj);
        self.push(APPROACH, w, None);
    }

    fn retreat(&mut self) {
        let n = self.n([0.8, 1.3]);
        let to = self.geo.rest[self.hand]
            + V3::new(
                self.rng.random_range(-15.0..15.0),
                0.0,
                self.rng.random_range(-15.0..15.0),
            );
        let w = self.reach(to, n, 30.0);
        self.target_obj = None;
        self.push(RETREAT, w, None);
    }

    fn lift(&mut self) {
        if self.grip.is_none() {
            if let Some(obj) = self.target_obj {
                let centre = self.scene.at(obj, self.now());
                self.grip = Some(Grip {
                    obj,
                    offset: centre - self.pos,
                    tilt: 0.0,
                    twist: 0.0,
                });
            }
        }
        let n = self.n([0.6, 1.1]);
        let h = self.style.lift_h * self.rng.random_range(0.85..1.15);
        let to = self.pos + V3::new(0.0, h, -30.0);
        let w = self.reach(to, n, 0.0);
        self.push(LIFT, w, None);
    }

    /// Puts the held object down at `spot` (its new resting centre); it stays there.
    fn place(&mut self, spot: V3) {
        let n = self.n([0.7, 1.2]);
        let Some(g) = self.grip else {
            let w = self.reach(self.pos - V3::new(0.0, 60.0, 0.0), n, 0.0);
            self.push(PLACE, w, None);
            return;
        };
        let to = spot - g.offset;
        let w = self.reach(to, n, 20.0);
        self.push(PLACE, w, None);
        self.scene.events.push((self.now(), g.obj, spot));
        self.grip = None;
        self.target_obj = Some(g.obj);
    }

    /// Puts the held object back where it was picked up, with some scatter.
    fn place_back(&mut self) {
        let Some(g) = self.grip else {
            return self.place(self.pos);
        };
        let mut spot = self.scene.at(g.obj, self.now());
        spot.x += self.rng.random_range(-40.0..40.0);
        spot.z += self.rng.random_range(-30.0..30.0);
        spot.y = self.geo.table_y + HEIGHT[g.obj] * 0.5;
        self.place(spot);
    }

    fn hold(&mut self, dur: [f64; 2]) {
        let n = self.n(dur);
        self.hold_frames(n);
    }

    fn hold_frames(&mut self, n: usize) {
        let w = self.sway(n, self.style.tremor_a, self.style.tremor_f);
        let keep = self.pos;
        self.push(HOLD, w, None);
        self.pos = keep;
    }

    /// A rhythmic primitive: the wrist first moves to `work` (first quarter), then oscillates
    /// about it with `osc(phase_seconds)` under a smooth envelope.
    fn stroke(&mut self, class: usize, work: V3, dur: [f64; 2], osc: impl Fn(f64) -> V3) {
        let n = self.n(dur);
        let from = self.pos;
        let w = (0..n)
            .map(|i| {
                let t = (i + 1) as f64 / n as f64;
                let base = from + (work - from) * min_jerk(t / 0.25);
                let end_blend = min_jerk((t - 0.85) / 0.15);
                base + osc(i as f64 / FPS) * envelope(t, 0.2) * (1.0 - 0.3 * end_blend)
            })
            .collect();
        self.push(class, w, None);
    }

    fn jit(&mut self) -> f64 {
        self.rng.random_range(0.9..1.1)
    }

    fn cut(&mut self, on: usize) {
        let work = self.scene.at(on, self.now()) + V3::new(0.0, 70.0, -40.0);
        let (f, a, d) = (
            self.style.cut_f * self.jit(),
            self.style.cut_a * self.jit(),
            self.style.cut_dir,
        );
        self.stroke(CUT, work, [4.0, 8.0], move |s| {
            d * (0.5 * a * (2.0 * std::f64::consts::PI * f * s).sin())
        });
    }

    fn hammer(&mut self, on: usize) {
        let work = self.scene.at(on, self.now()) + V3::new(0.0, 110.0, -60.0);
        let (f, a) = (
            self.style.hammer_f * self.jit(),
            self.style.hammer_a * self.jit(),
        );
        self.stroke(HAMMER, work, [4.0, 8.0], move |s| {
            // Slow rise over 70 % of the cycle, fast accelerating blow in the last 30 %.
            let p = (s * f).fract();
            let y = if p < 0.7 {
                min_jerk(p / 0.7)
            } else {
                1.0 - ((p - 0.7) / 0.3).powi(2)
            };
            V3::new(0.0, a * y, 0.1 * a * y)
        });
    }

    fn saw(&mut self, on: usize) {
        let work = self.scene.at(on, self.now()) + V3::new(-90.0, 70.0, -40.0);
        let (f, a, d) = (
            self.style.saw_f * self.jit(),
            self.style.saw_a * self.jit(),
            self.style.saw_dir,
        );
        self.stroke(SAW, work, [4.0, 8.0], move |s| {
            d * (0.5 * a * (2.0 * std::f64::consts::PI * f * s).sin())
        });
    }

    fn circle(&mut self, class: usize, work: V3, dur: [f64; 2], f: f64, r: f64, sink: f64) {
        let total = dur[1] * 2.0;
        self.stroke(class, work, dur, move |s| {
            let w = 2.0 * std::f64::consts::PI * f * s;
            V3::new(r * w.cos(), -sink * (s / total), r * w.sin())
        });
    }

    fn stir(&mut self, bowl: usize) {
        let work = self.scene.at(bowl, self.now()) + V3::new(0.0, 140.0, -50.0);
        let (f, r) = (
            self.style.stir_f * self.jit(),
            self.style.stir_r * self.jit(),
        );
        self.circle(STIR, work, [4.0, 7.0], f, r, 0.0);
    }

    /// Screwing: the wrist moves over the hard drive, then stays nearly still and sinks
    /// slowly with the screw, while the forearm turns the screwdriver back and forth about its
    /// axis (the tool's centre swings about the grip: it moves relative to the wrist, which no
    /// known class does; the elbow swings with the forearm).
    fn screw(&mut self, at: usize) {
        let work = self.scene.at(at, self.now()) + V3::new(0.0, 120.0, -40.0);
        let (f, a, sink) = (
            self.style.screw_f * self.jit(),
            self.style.screw_a * self.jit(),
            self.style.screw_sink * self.jit(),
        );
        let n = self.n([4.0, 8.0]);
        let from = self.pos;
        let (ta, tf) = (self.style.tremor_a, self.style.tremor_f);
        let mut wrists = Vec::with_capacity(n);
        let mut twists = Vec::with_capacity(n);
        for i in 0..n {
            let t = (i + 1) as f64 / n as f64;
            let s = i as f64 / FPS;
            let w = 2.0 * std::f64::consts::PI;
            let base = from + (work - from) * min_jerk(t / 0.25);
            let down = V3::new(0.0, -sink * min_jerk((t - 0.2) / 0.8), 0.0);
            let tremor = V3::new(
                ta * (w * tf * s).sin(),
                0.6 * ta * (1.3 * w * tf * s).sin(),
                0.0,
            );
            wrists.push(base + down + tremor);
            twists.push(a * envelope(t, 0.2) * (w * f * s).sin());
        }
        self.push_turned(SCREW, wrists, None, Some(twists));
    }

    fn wipe(&mut self) {
        let work = V3::new(
            self.geo.rest[self.hand].x * 0.3,
            self.geo.table_y + 45.0,
            self.geo.rest[self.hand].z + 160.0,
        );
        let (f, a) = (
            self.style.wipe_f * self.jit(),
            self.style.wipe_a * self.jit(),
        );
        self.stroke(WIPE, work, [4.0, 8.0], move |s| {
            let w = 2.0 * std::f64::consts::PI * f * s;
            V3::new(0.5 * a * w.sin(), 0.0, 25.0 * (0.5 * w).sin())
        });
    }

    /// Tilting primitives (pour, drink): the wrist goes to `work` and the held object turns
    /// about the grip, so its centre arcs.
    fn tilted(
        &mut self,
        class: usize,
        work: V3,
        dur: [f64; 2],
        angle: f64,
        osc_f: f64,
        back: bool,
    ) {
        let n = self.n(dur);
        let from = self.pos;
        let mut wrists = Vec::with_capacity(n);
        let mut tilts = Vec::with_capacity(n);
        for i in 0..n {
            let t = (i + 1) as f64 / n as f64;
            let go = min_jerk(t / 0.3);
            let ret = if back { min_jerk((t - 0.7) / 0.3) } else { 0.0 };
            wrists.push(from + (work - from) * (go - ret));
            let s = i as f64 / FPS;
            tilts.push(
                envelope(t, 0.3)
                    * angle
                    * (1.0 + 0.15 * (2.0 * std::f64::consts::PI * osc_f * s).sin()),
            );
        }
        self.push(class, wrists, Some(tilts));
    }

    fn pour(&mut self, into: usize) {
        let target = self.scene.at(into, self.now());
        let above = self.style.pour_h * self.jit();
        let work = target + V3::new(-110.0, HEIGHT[into] * 0.5 + above, -60.0);
        let (a, f) = (self.style.pour_angle * self.jit(), self.style.pour_f);
        self.tilted(POUR, work, [3.0, 6.0], a, f, false);
    }

    fn drink(&mut self) {
        // The cup comes up to the mouth, the subject bowing toward it by a varying amount.
        let bow = self.rng.random_range(120.0..260.0);
        let work = self.geo.mouth + V3::new(0.0, -60.0 - bow, 120.0 + 0.3 * bow);
        let a = self.style.drink_angle * self.jit();
        self.tilted(DRINK, work, [2.5, 4.0], a, 0.3, true);
    }

    /// Support hand: approach `obj` so as to be there by frame `from`, hold it until `to`,
    /// then retreat. Frames before are idle.
    fn support_hold(&mut self, obj: usize, from: usize, to: usize) {
        let approach_n = frames_of(1.1, self.tempo, FPS);
        let start = from.saturating_sub(approach_n);
        if start > self.now() {
            self.idle_frames(start - self.now());
        }
        if self.now() >= to {
            return;
        }
        self.approach(obj);
        if to > self.now() {
            self.hold_frames(to - self.now());
        }
        self.retreat();
    }

    /// Stays idle up to frame `len`.
    fn pad(&mut self, len: usize) {
        if len > self.now() {
            self.idle_frames(len - self.now());
        }
    }
}

/// Object layout of a task: (object, lateral x, forward distance from the body) in the
/// canonical frame (dominant side at −x).
fn scene_for(task: &str) -> Vec<(usize, f64, f64)> {
    match task {
        "cooking" => vec![
            (KNIFE, -260.0, 300.0),
            (BOARD, -60.0, 340.0),
            (BANANA, 90.0, 320.0),
        ],
        "cooking_with_bowls" => vec![
            (KNIFE, -280.0, 300.0),
            (BOARD, -60.0, 330.0),
            (BANANA, -60.0, 330.0),
            (BOWL, 40.0, 380.0),
            (WHISK, -250.0, 330.0),
        ],
        "pouring" => vec![
            (BOTTLE, -250.0, 360.0),
            (CUP, 30.0, 330.0),
            (BOWL, 150.0, 380.0),
        ],
        "wiping" => vec![(SPONGE, -240.0, 300.0), (BOWL, 140.0, 380.0)],
        "cereals" => vec![
            (CEREALS, -260.0, 380.0),
            (BOTTLE, -130.0, 420.0),
            (BOWL, 40.0, 330.0),
            (WHISK, -300.0, 280.0),
        ],
        "hard_drive" | "free_hard_drive" => {
            vec![(SCREWDRIVER, -250.0, 300.0), (HARDDRIVE, 0.0, 340.0)]
        }
        "hammering" => vec![(HAMMER_O, -260.0, 320.0), (WEDGE, 0.0, 350.0)],
        "sawing" => vec![(SAW_O, -260.0, 300.0), (WEDGE, 0.0, 360.0)],
        _ => vec![],
    }
}

/// The canonical recording before it is split into per-hand views.
struct World {
    /// Per frame: the 12 layout joints with the dominant arm in the right slots, then the
    /// support arm (shoulder, elbow, wrist) at indices 12..15.
    frames: Vec<SimFrame>,
    dominant: Vec<i32>,
    support: Vec<i32>,
}

pub(crate) fn simulate(
    cfg: &SynthConfig,
    subject: &SubjectParams,
    spec: &TakeSpec,
    rng: &mut ChaCha8Rng,
) -> Result<SimTake> {
    let world = simulate_world(cfg, subject, spec, rng);
    let dominant_view = (spec.hand == Hand::Right) != subject.left_handed;
    let mut take = if dominant_view {
        SimTake {
            frames: world
                .frames
                .iter()
                .map(|f| SimFrame {
                    joints: f.joints[..12].to_vec(),
                    conf: f.conf[..12].to_vec(),
                    objects: f.objects.clone(),
                })
                .collect(),
            labels: world.dominant,
        }
    } else {
        SimTake {
            frames: world.frames.iter().map(mirrored_support_view).collect(),
            labels: world.support,
        }
    };
    // Each hand's annotation is its own, so each gets its own boundary noise.
    let mut lrng = ChaCha8Rng::seed_from_u64(
        rng.random::<u64>() ^ if spec.hand == Hand::Left { 0xA5A5 } else { 0 },
    );
    jitter_labels(&mut take.labels, cfg.label_jitter, &mut lrng);
    Ok(take)
}

/// Mirrors the canonical frame (x → −x) and moves the support arm into the right-arm slots.
fn mirrored_support_view(f: &SimFrame) -> SimFrame {
    let m = |p: [f64; 3], c: f32| {
        if c > 0.0 {
            [-p[0], p[1], p[2]]
        } else {
            [0.0; 3]
        }
    };
    // Layout joints: 0 Nose, 1 Neck, 2-4 R arm, 5 MidHip, 6 RHip, 7 LHip, 8 REye, 9 LEye, 10 REar, 11 LEar.
    let src: [usize; 12] = [0, 1, 12, 13, 14, 5, 7, 6, 9, 8, 11, 10];
    let joints = src.iter().map(|&s| m(f.joints[s], f.conf[s])).collect();
    let conf = src.iter().map(|&s| f.conf[s]).collect();
    let objects = f
        .objects
        .iter()
        .map(|o| SimObject {
            centre: [-o.centre[0], o.centre[1], o.centre[2]],
            ..o.clone()
        })
        .collect();
    SimFrame {
        joints,
        conf,
        objects,
    }
}

fn simulate_world(
    cfg: &SynthConfig,
    subject: &SubjectParams,
    spec: &TakeSpec,
    rng: &mut ChaCha8Rng,
) -> World {
    let style = Style::draw(cfg, subject);
    let s = subject.scale;
    let tempo = subject.tempo * rng.random_range(0.93..1.07);
    let table_y = -400.0 + rng.random_range(-60.0..60.0);
    let z_body = -1600.0 + rng.random_range(-80.0..80.0);
    let x_body = rng.random_range(-60.0..60.0);
    let hip = V3::new(x_body, table_y + 180.0 * s, z_body);
    let rest = [
        V3::new(x_body - 190.0 * s, table_y + 40.0, z_body + 230.0 * s),
        V3::new(x_body + 190.0 * s, table_y + 40.0, z_body + 230.0 * s),
    ];
    let mouth = hip + V3::new(0.0, 650.0 * s, 90.0 * s);
    let geo = Geo {
        table_y,
        rest,
        mouth,
    };

    let mut initial = vec![None; 14];
    let reach = s.sqrt();
    for (obj, x, d) in scene_for(&spec.task) {
        initial[obj] = Some(V3::new(
            x_body + x * reach + rng.random_range(-30.0..30.0),
            table_y + HEIGHT[obj] * 0.5,
            z_body + d * reach + rng.random_range(-30.0..30.0),
        ));
    }
    if let (Some(board), Some(b)) = (initial[BOARD], initial[BANANA].as_mut()) {
        // In cooking-with-bowls the fruit already lies on the board.
        if spec.task == "cooking_with_bowls" {
            *b = board + V3::new(30.0, 30.0, 0.0);
        }
    }
    let mut scene = Scene {
        initial,
        events: vec![],
    };

    let mut drng = ChaCha8Rng::seed_from_u64(rng.random());
    let mut srng = ChaCha8Rng::seed_from_u64(rng.random());
    let gap = cfg.gap_s;
    let (dom_frames, dom_labels, dom_segments) = {
        let mut d = Track {
            frames: vec![],
            labels: vec![],
            segments: vec![],
            pos: rest[0],
            grip: None,
            target_obj: None,
            hand: 0,
            style: &style,
            geo: &geo,
            tempo,
            rng: &mut drng,
            scene: &mut scene,
        };
        dominant_script(&mut d, &spec.task, spec.novel_variant, gap);
        let segs = d.segments.clone();
        (d.frames, d.labels, segs)
    };
    let len = dom_frames.len();
    let within = |class: usize| -> Vec<(usize, usize)> {
        dom_segments
            .iter()
            .filter(|s| s.0 == class)
            .map(|s| (s.1, s.2))
            .collect()
    };
    let (sup_frames, sup_labels) = {
        let mut t = Track {
            frames: vec![],
            labels: vec![],
            segments: vec![],
            pos: rest[1],
            grip: None,
            target_obj: None,
            hand: 1,
            style: &style,
            geo: &geo,
            tempo,
            rng: &mut srng,
            scene: &mut scene,
        };
        support_script(&mut t, &spec.task, &within);
        t.pad(len);
        t.frames.truncate(len);
        t.labels.truncate(len);
        (t.frames, t.labels)
    };

    // Kinematics, then objects from the wrists the arms actually reach.
    let mut frames = Vec::with_capacity(len);
    let mut obj_pos: Vec<Option<V3>> = scene.initial.clone();
    for i in 0..len {
        let wd = dom_frames[i].wrist;
        let ws = sup_frames[i].wrist;
        let t = i as f64 / FPS;
        // Turning a held tool about its axis swings the forearm, and the elbow with it.
        let swivels = [&dom_frames[i], &sup_frames[i]]
            .map(|hf| subject.swivel + ELBOW_TWIST * hf.grip.map_or(0.0, |g| g.twist));
        let (joints, actual) = body(hip, s, swivels, wd, ws, t);
        for (h, hf) in [(0usize, &dom_frames[i]), (1, &sup_frames[i])] {
            if let Some(g) = hf.grip {
                let rot = Rotation3::from_axis_angle(
                    &V3::z_axis(),
                    if h == 0 { -g.tilt } else { g.tilt },
                ) * Rotation3::from_axis_angle(&V3::y_axis(), g.twist);
                obj_pos[g.obj] = Some(actual[h] + rot * g.offset);
            }
        }
        let objects = obj_pos
            .iter()
            .enumerate()
            .filter_map(|(k, p)| {
                p.map(|p| SimObject {
                    label: BIMACS_OBJECTS[k].to_string(),
                    instance: k as i32,
                    centre: [p.x, p.y, p.z],
                    corners: vec![],
                })
            })
            .collect();
        let conf = vec![1.0; joints.len()];
        frames.push(SimFrame {
            joints,
            conf,
            objects,
        });
    }
    let mut nrng = ChaCha8Rng::seed_from_u64(rng.random());
    add_joint_nuisance(&mut frames, subject.noise_mm, cfg, &mut nrng);
    add_object_nuisance(&mut frames, subject.noise_mm * 0.7, cfg, &mut nrng);
    World {
        frames,
        dominant: dom_labels,
        support: sup_labels,
    }
}

fn dominant_script(d: &mut Track<'_>, task: &str, novel: bool, gap: [f64; 2]) {
    let reps = |d: &mut Track<'_>| d.rng.random_range(2..=4usize);
    let edge = [gap[0] + 1.0, gap[1] + 2.0];
    d.idle(edge);
    match task {
        "cooking" => {
            d.approach(BANANA);
            d.lift();
            let board = d.scene.at(BOARD, d.now()) + V3::new(0.0, 30.0, 0.0);
            d.place(board);
            d.retreat();
            d.idle(gap);
            d.approach(KNIFE);
            d.lift();
            for r in 0..reps(d) {
                if r > 0 {
                    d.hold([0.8, 2.0]);
                }
                d.cut(BANANA);
            }
            d.place_back();
            d.retreat();
        }
        "cooking_with_bowls" => {
            d.approach(KNIFE);
            d.lift();
            for r in 0..reps(d) {
                if r > 0 {
                    d.hold([0.8, 2.0]);
                }
                d.cut(BANANA);
            }
            d.place_back();
            d.retreat();
            d.idle(gap);
            d.approach(WHISK);
            d.lift();
            d.stir(BOWL);
            d.hold([0.8, 1.5]);
            d.stir(BOWL);
            d.place_back();
            d.retreat();
        }
        "pouring" => {
            d.approach(BOTTLE);
            d.lift();
            d.pour(CUP);
            d.hold([0.6, 1.5]);
            d.pour(BOWL);
            d.hold([0.6, 1.5]);
            d.pour(CUP);
            d.place_back();
            d.retreat();
            if novel {
                d.idle(gap);
                d.approach(CUP);
                d.lift();
                d.drink();
                d.hold([0.6, 1.5]);
                d.drink();
                d.place_back();
                d.retreat();
            }
        }
        "wiping" => {
            d.approach(SPONGE);
            d.lift();
            for r in 0..reps(d) {
                if r > 0 {
                    d.hold([0.6, 1.5]);
                }
                d.wipe();
            }
            d.place_back();
            d.retreat();
        }
        "cereals" => {
            d.approach(CEREALS);
            d.lift();
            d.pour(BOWL);
            d.place_back();
            d.retreat();
            d.idle(gap);
            d.approach(BOTTLE);
            d.lift();
            d.pour(BOWL);
            d.place_back();
            d.retreat();
            d.idle(gap);
            d.approach(WHISK);
            d.lift();
            d.stir(BOWL);
            d.place_back();
            d.retreat();
        }
        "hard_drive" => {
            d.approach(SCREWDRIVER);
            d.lift();
            for r in 0..reps(d) {
                if r > 0 {
                    d.hold([0.8, 2.0]);
                }
                d.screw(HARDDRIVE);
            }
            d.place_back();
            d.retreat();
        }
        "free_hard_drive" => {
            d.approach(HARDDRIVE);
            d.lift();
            d.hold([2.0, 4.0]);
            d.place_back();
            d.retreat();
            d.idle(gap);
            d.approach(SCREWDRIVER);
            d.lift();
            if novel {
                d.screw(HARDDRIVE);
                d.hold([0.8, 2.0]);
                d.screw(HARDDRIVE);
            } else {
                d.hold([3.0, 6.0]);
            }
            d.place_back();
            d.retreat();
        }
        "hammering" => {
            d.approach(HAMMER_O);
            d.lift();
            for r in 0..reps(d) {
                if r > 0 {
                    d.hold([0.8, 2.0]);
                }
                d.hammer(WEDGE);
            }
            d.place_back();
            d.retreat();
        }
        "sawing" => {
            d.approach(SAW_O);
            d.lift();
            for r in 0..reps(d) {
                if r > 0 {
                    d.hold([0.8, 2.0]);
                }
                d.saw(WEDGE);
            }
            d.place_back();
            d.retreat();
        }
        _ => {}
    }
    d.idle(edge);
}

/// The support hand steadies what the dominant hand works on, in sync with it.
fn support_script(t: &mut Track<'_>, task: &str, dom: &dyn Fn(usize) -> Vec<(usize, usize)>) {
    let span = |segs: Vec<(usize, usize)>| -> Option<(usize, usize)> {
        Some((segs.first()?.0, segs.last()?.1))
    };
    let mut windows: Vec<(usize, usize, usize)> = vec![];
    match task {
        "cooking" | "cooking_with_bowls" => {
            if let Some((a, b)) = span(dom(CUT)) {
                windows.push((BANANA, a, b));
            }
            if let Some((a, b)) = span(dom(STIR)) {
                windows.push((BOWL, a, b));
            }
        }
        "pouring" => {
            let pours = dom(POUR);
            if let Some(&(a, b)) = pours.first() {
                windows.push((CUP, a, b));
            }
            if let Some(&(a, b)) = pours.get(1) {
                windows.push((BOWL, a, b));
            }
            if let Some(&(a, b)) = pours.get(2) {
                windows.push((CUP, a, b));
            }
        }
        "cereals" => {
            let mut all = dom(POUR);
            all.extend(dom(STIR));
            if let Some((a, b)) = span(all) {
                windows.push((BOWL, a, b));
            }
        }
        "wiping" => {
            if let Some((a, b)) = span(dom(WIPE)) {
                windows.push((BOWL, a, b));
            }
        }
        "hard_drive" | "free_hard_drive" => {
            if let Some((a, b)) = span(dom(SCREW)) {
                windows.push((HARDDRIVE, a, b));
            }
        }
        "hammering" => {
            if let Some((a, b)) = span(dom(HAMMER)) {
                windows.push((WEDGE, a, b));
            }
        }
        "sawing" => {
            if let Some((a, b)) = span(dom(SAW)) {
                windows.push((WEDGE, a, b));
            }
        }
        _ => {}
    }
    windows.sort_by_key(|w| w.1);
    for (obj, a, b) in windows {
        if task == "wiping" {
            // The support hand lifts the bowl out of the way while the table is wiped.
            let lead = frames_of(2.0, t.tempo, FPS);
            t.pad(a.saturating_sub(lead));
            t.approach(obj);
            t.lift();
            if b > t.now() {
                t.hold_frames(b - t.now());
            }
            t.place_back();
            t.retreat();
        } else {
            t.support_hold(obj, a, b);
        }
    }
}

/// Body joints for one frame; returns the 15 canonical joints (12 layout joints with the
/// dominant arm in the right slots, then support shoulder, elbow, wrist) and the wrist
/// positions the arms actually reach.
fn body(hip: V3, s: f64, swivel: [f64; 2], wd: V3, ws: V3, t: f64) -> (Vec<[f64; 3]>, [V3; 2]) {
    let sway = V3::new(
        6.0 * (0.31 * t).sin(),
        3.0 * (0.23 * t + 1.0).sin(),
        5.0 * (0.17 * t + 2.0).sin(),
    );
    let mid = hip + sway;
    // Lean forward (toward +z) as far as a hand's target is beyond a comfortable reach of
    // the upright shoulder; turn toward the dominant hand.
    let reach = 570.0 * s;
    let need = |w: V3, side: f64| {
        let sh0 = mid + V3::new(side * 165.0 * s, 475.0 * s, 0.0);
        ((w - sh0).norm() - 0.8 * reach).max(0.0)
    };
    let lean = (need(wd, -1.0).max(need(ws, 1.0)) / (200.0 * s)).min(1.0) * 0.65;
    let focus = wd * 0.65 + ws * 0.35;
    let yaw_body = (0.25 * (focus.x - mid.x).atan2((focus.z - mid.z).max(1.0))).clamp(-0.25, 0.25);
    let r_body = Rotation3::from_axis_angle(&V3::y_axis(), yaw_body)
        * Rotation3::from_axis_angle(&V3::x_axis(), lean);
    let neck = mid + r_body * V3::new(0.0, 500.0 * s, 0.0);
    let sh = [
        neck + r_body * V3::new(-165.0 * s, -25.0 * s, 0.0),
        neck + r_body * V3::new(165.0 * s, -25.0 * s, 0.0),
    ];
    let yaw_head = (0.6 * (focus.x - neck.x).atan2((focus.z - neck.z).max(1.0))).clamp(-0.6, 0.6);
    let r_head = Rotation3::from_axis_angle(&V3::y_axis(), yaw_head)
        * Rotation3::from_axis_angle(&V3::x_axis(), lean * 0.5 + 0.2);
    let nose = neck + r_head * V3::new(0.0, 190.0 * s, 70.0 * s);
    let head = |v: V3| nose + r_head * (v * s);
    let (e_d, w_d) = arm(sh[0], wd, 300.0 * s, 270.0 * s, swivel[0], -1.0);
    let (e_s, w_s) = arm(sh[1], ws, 300.0 * s, 270.0 * s, swivel[1], 1.0);
    let r_hip = Rotation3::from_axis_angle(&V3::y_axis(), yaw_body * 0.4);
    let pts = [
        nose,
        neck,
        sh[0],
        e_d,
        w_d,
        mid,
        mid + r_hip * V3::new(-105.0 * s, -15.0 * s, 0.0),
        mid + r_hip * V3::new(105.0 * s, -15.0 * s, 0.0),
        head(V3::new(-32.0, 35.0, -25.0)),
        head(V3::new(32.0, 35.0, -25.0)),
        head(V3::new(-75.0, 5.0, -95.0)),
        head(V3::new(75.0, 5.0, -95.0)),
        sh[1],
        e_s,
        w_s,
    ];
    (pts.iter().map(|p| [p.x, p.y, p.z]).collect(), [w_d, w_s])
}

/// Analytic two-link IK: the wrist goes to `target` if reachable (else as far as the arm
/// allows along the same line); the elbow lies on the IK circle, swung down and outward by
/// the subject's swivel angle. `side` is −1 for the arm at −x.
fn arm(shoulder: V3, target: V3, l1: f64, l2: f64, swivel: f64, side: f64) -> (V3, V3) {
    let mut d = target - shoulder;
    let dist = d.norm().max(1e-6);
    let dir = d / dist;
    let dist_c = dist.clamp((l1 - l2).abs() + 1.0, 0.995 * (l1 + l2));
    d = dir * dist_c;
    let wrist = shoulder + d;
    let a = (l1 * l1 - l2 * l2 + dist_c * dist_c) / (2.0 * dist_c);
    let r = (l1 * l1 - a * a).max(0.0).sqrt();
    let centre = shoulder + dir * a;
    let perp = |v: V3| {
        let p = v - dir * v.dot(&dir);
        if p.norm() < 1e-9 {
            V3::new(1.0, 0.0, 0.0)
        } else {
            p.normalize()
        }
    };
    let down = perp(V3::new(0.0, -1.0, 0.0));
    let out = perp(V3::new(side, 0.0, 0.0));
    let e_dir = (down * swivel.cos() + out * swivel.sin()).normalize();
    (centre + e_dir * r, wrist)
}
