//! H2O-style recordings: two 21-joint hands and the 8 box corners of the manipulated object,
//! seen from a head-mounted camera (OpenCV camera frame: x right, y down, z forward), 30 fps.
//!
//! Both hands are simulated together on one timeline because most H2O actions are bimanual
//! (one hand holds the bottle, the other twists the cap). Each hand is a wrist pose
//! (position + orientation) with five 4-joint finger chains whose flexion sets the grasp
//! aperture; a held object is rigidly attached to the hand's pose, so turning the wrist
//! (pour, open) turns the box corners.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{
    add_joint_nuisance, add_object_nuisance, envelope, frames_of, jitter_labels, min_jerk,
    overlapped, uniform, SimFrame, SimObject, SimTake, SubjectParams, SynthConfig, TakeSpec,
    TaskInfo,
};
use crate::error::{Error, Result};
use crate::layout::Layout;

type V3 = Vector3<f64>;
type Q = UnitQuaternion<f64>;

const FPS: f64 = 30.0;
const PI: f64 = std::f64::consts::PI;

/// One task per object, in the style of the real takes. Every object has a test variant
/// with novel actions (put in cocoa/cappuccino, apply, read, spray, squeeze).
pub(crate) const TASKS: [TaskInfo; 8] = [
    TaskInfo {
        name: "book",
        test_only: false,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "espresso",
        test_only: false,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "lotion",
        test_only: false,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "spray",
        test_only: false,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "milk",
        test_only: false,
        has_novel_variant: false,
    },
    TaskInfo {
        name: "cocoa",
        test_only: false,
        has_novel_variant: true,
    },
    TaskInfo {
        name: "chips",
        test_only: false,
        has_novel_variant: false,
    },
    TaskInfo {
        name: "cappuccino",
        test_only: false,
        has_novel_variant: true,
    },
];

/// Box size (x width, y height, z depth) in mm of each object, upright on the table.
fn size_of(obj: &str) -> V3 {
    match obj {
        "book" => V3::new(150.0, 30.0, 210.0),
        "espresso" => V3::new(120.0, 60.0, 80.0),
        "lotion" => V3::new(50.0, 170.0, 35.0),
        "spray" => V3::new(55.0, 200.0, 55.0),
        "milk" => V3::new(70.0, 200.0, 70.0),
        "cocoa" => V3::new(80.0, 130.0, 80.0),
        "chips" => V3::new(75.0, 230.0, 75.0),
        _ => V3::new(110.0, 150.0, 60.0),
    }
}

/// A subject's rhythms and amplitudes (drawn once per subject).
#[derive(Debug, Clone)]
struct Style {
    twist_f: f64,
    twist_a: f64,
    pour_angle: f64,
    spray_f: f64,
    spray_a: f64,
    squeeze_f: f64,
    squeeze_a: f64,
    rub_f: f64,
    rub_r: f64,
    read_f: f64,
    shake_f: f64,
    shake_a: f64,
    sway: f64,
    /// Finger bone length scale per finger (thumb … little).
    fingers: [f64; 5],
}

impl Style {
    fn draw(cfg: &SynthConfig, subject: &SubjectParams) -> Style {
        let o = cfg.overlap;
        let mut r = ChaCha8Rng::seed_from_u64(subject.style_seed ^ 0x4832_4F00);
        let mut fingers = [1.0; 5];
        for f in fingers.iter_mut() {
            *f = subject.scale * r.random_range(0.94..1.06);
        }
        Style {
            twist_f: uniform(&mut r, [0.9, 1.6]),
            twist_a: uniform(&mut r, [0.4, 0.7]),
            pour_angle: uniform(&mut r, [1.4, 1.9]),
            spray_f: uniform(&mut r, overlapped([1.5, 2.5], [0.8, 1.6], o)),
            spray_a: uniform(&mut r, overlapped([0.5, 0.7], [0.2, 0.35], o)),
            squeeze_f: uniform(&mut r, overlapped([0.8, 1.6], [1.5, 2.5], o)),
            squeeze_a: uniform(&mut r, overlapped([0.2, 0.35], [0.5, 0.7], o)),
            rub_f: uniform(&mut r, [1.0, 2.0]),
            rub_r: uniform(&mut r, [15.0, 35.0]),
            read_f: uniform(&mut r, [0.2, 0.4]),
            shake_f: uniform(&mut r, [1.5, 2.5]),
            shake_a: uniform(&mut r, [0.5, 0.9]),
            sway: uniform(&mut r, [2.0, 6.0]),
            fingers,
        }
    }
}

/// Pose of one hand: wrist position, orientation, flexion of thumb … little (0 open, 1 fist).
#[derive(Debug, Clone, Copy)]
struct HandPose {
    wrist: V3,
    rot: Q,
    flex: [f64; 5],
}

impl HandPose {
    fn lerp(&self, to: &HandPose, t: f64) -> HandPose {
        let mut flex = self.flex;
        for (f, g) in flex.iter_mut().zip(to.flex) {
            *f += (g - *f) * t;
        }
        HandPose {
            wrist: self.wrist + (to.wrist - self.wrist) * t,
            rot: self.rot.slerp(&to.rot, t),
            flex,
        }
    }
}

/// The object's pose, and the hand holding it with the pose relative to that hand.
#[derive(Debug, Clone, Copy)]
struct ObjState {
    centre: V3,
    rot: Q,
    held: Option<(usize, V3, Q)>,
}

struct Sim<'a> {
    hands: [HandPose; 2],
    obj: ObjState,
    size: V3,
    label: String,
    rest: [HandPose; 2],
    /// Index of the dominant hand (0 = left, 1 = right).
    dom: usize,
    table_y: f64,
    style: &'a Style,
    tempo: f64,
    rng: &'a mut ChaCha8Rng,
    layout: &'a Layout,
    out_hands: Vec<[HandPose; 2]>,
    out_obj: Vec<(V3, Q)>,
    labels: Vec<i32>,
}

/// Idle hand motion of hand `h` at `s` seconds into a segment.
fn sway_at(style: &Style, h: usize, s: f64) -> V3 {
    let a = style.sway;
    V3::new(
        a * (1.1 * s + h as f64).sin(),
        0.7 * a * (0.8 * s + 2.0 * h as f64).sin(),
        0.5 * a * (0.6 * s).sin(),
    )
}

/// Base orientation: fingers forward (+z), palm down; `roll` turns the palm about the
/// finger axis, `pitch` tips the fingers down.
fn orient(yaw: f64, pitch: f64, roll: f64) -> Q {
    Q::from_axis_angle(&V3::y_axis(), yaw)
        * Q::from_axis_angle(&V3::x_axis(), pitch)
        * Q::from_axis_angle(&V3::z_axis(), roll)
}

impl<'a> Sim<'a> {
    fn other(&self) -> usize {
        1 - self.dom
    }
    /// +1 for the right hand, −1 for the left (mirror-symmetric motions).
    fn side(&self, h: usize) -> f64 {
        if h == 1 {
            1.0
        } else {
            -1.0
        }
    }

    fn n(&mut self, dur: [f64; 2]) -> usize {
        let d = uniform(self.rng, dur);
        frames_of(d, self.tempo, FPS)
    }

    fn class(&self, name: &str) -> Result<i32> {
        self.layout
            .class_id(name)
            .map(|c| c as i32)
            .ok_or_else(|| Error::Other(format!("synth: no class `{name}`")))
    }

    /// Records one frame with the hands at `poses`; the held object follows its hand.
    fn frame(&mut self, poses: [HandPose; 2], class: i32) {
        self.hands = poses;
        if let Some((h, p, q)) = self.obj.held {
            let hp = &self.hands[h];
            self.obj.centre = hp.wrist + hp.rot * p;
            self.obj.rot = hp.rot * q;
        }
        self.out_hands.push(self.hands);
        self.out_obj.push((self.obj.centre, self.obj.rot));
        self.labels.push(class);
    }

    fn attach(&mut self, h: usize) {
        let hp = self.hands[h];
        let inv = hp.rot.inverse();
        self.obj.held = Some((h, inv * (self.obj.centre - hp.wrist), inv * self.obj.rot));
    }

    /// Runs `n` frames in which each hand moves from its current pose toward a key pose
    /// (`to` and `window` are ordered [dominant, other]; `extra` sees poses by hand index)
    /// on a minimum-jerk profile, plus a per-frame offset from `extra(t, seconds) -> deltas`.
    fn segment(
        &mut self,
        class: i32,
        n: usize,
        to: [Option<HandPose>; 2],
        window: [(f64, f64); 2],
        extra: &dyn Fn(f64, f64, &[HandPose; 2]) -> [HandPose; 2],
    ) {
        let from = self.hands;
        for i in 0..n {
            let t = (i + 1) as f64 / n as f64;
            let mut poses = from;
            for (slot, h) in [self.dom, 1 - self.dom].into_iter().enumerate() {
                if let Some(k) = to[slot] {
                    let (a, b) = window[slot];
                    let u = min_jerk((t - a) / (b - a).max(1e-6));
                    poses[h] = from[h].lerp(&k, u);
                }
            }
            let poses = extra(t, i as f64 / FPS, &poses);
            self.frame(poses, class);
        }
    }

    fn sway(&self, h: usize, s: f64) -> V3 {
        sway_at(self.style, h, s)
    }

    /// Background: free hands drift back to rest, the holding hand keeps still.
    fn background(&mut self, dur: [f64; 2]) -> Result<()> {
        let n = self.n(dur);
        let c = self.class("background")?;
        let held_by = self.obj.held.map(|h| h.0);
        // Key poses are given as [dominant, other].
        let to = [self.dom, 1 - self.dom].map(|h| (held_by != Some(h)).then_some(self.rest[h]));
        let sway = [self.sway(0, 0.0), self.sway(1, 0.0)];
        let style = self.style.clone();
        self.segment(c, n, to, [(0.0, 0.8), (0.0, 0.8)], &move |_t, s, p| {
            let mut p = *p;
            for (h, hp) in p.iter_mut().enumerate() {
                // Small idle motion, zero at the segment start so poses stay continuous.
                hp.wrist += sway_at(&style, h, s) - sway[h];
            }
            p
        });
        Ok(())
    }

    /// Pose of hand `h` grasping the object from its side, palm toward it.
    fn grasp_pose(&self, h: usize, at: V3, rot: &Q, size: &V3) -> HandPose {
        let side = self.side(h);
        let aperture = (0.95 - size.x.min(size.z) / 110.0).clamp(0.35, 0.8);
        let local = V3::new(side * (size.x * 0.5 + 22.0), size.y.min(120.0) * 0.1, -55.0);
        HandPose {
            wrist: at + rot * local,
            rot: rot * orient(0.0, 0.0, -side * PI / 2.0),
            flex: [aperture * 0.8, aperture, aperture, aperture, aperture],
        }
    }

    fn grab(&mut self) -> Result<()> {
        let c = self.class(&format!("grab {}", self.label))?;
        let n = self.n([1.0, 1.8]);
        let d = self.dom;
        let key = self.grasp_pose(
            d,
            self.obj.centre,
            &self.obj.rot.clone(),
            &self.size.clone(),
        );
        let mut open = key;
        open.flex = [0.1; 5];
        let closed = key.flex;
        self.segment(
            c,
            n,
            [Some(open), None],
            [(0.0, 0.75), (0.0, 1.0)],
            &move |t, _s, p| {
                let mut p = *p;
                let u = min_jerk((t - 0.7) / 0.3);
                for (f, g) in p[d].flex.iter_mut().zip(closed) {
                    *f += (g - *f) * u;
                }
                p
            },
        );
        self.attach(d);
        Ok(())
    }

    /// Where the dominant hand presents the object for two-handed work, upright.
    fn work_pose(&mut self, up: f64, tilt: f64) -> HandPose {
        let d = self.dom;
        let centre = V3::new(
            self.side(d) * 40.0,
            self.table_y + self.size.y * 0.5 + up,
            340.0,
        );
        let rot = Q::from_axis_angle(&V3::y_axis(), self.rng.random_range(-0.2..0.2))
            * Q::from_axis_angle(&V3::z_axis(), -self.side(d) * tilt);
        let mut p = self.grasp_pose(d, centre, &rot, &self.size.clone());
        p.flex = self.hands[d].flex;
        p
    }

    fn place(&mut self) -> Result<()> {
        let c = self.class(&format!("place {}", self.label))?;
        let n = self.n([1.0, 1.6]);
        let d = self.dom;
        let spot = V3::new(
            self.rng.random_range(-80.0..80.0),
            self.table_y + self.size.y * 0.5,
            self.rng.random_range(370.0..440.0),
        );
        let rot = Q::from_axis_angle(&V3::y_axis(), self.rng.random_range(-0.4..0.4));
        let mut key = self.grasp_pose(d, spot, &rot, &self.size.clone());
        key.flex = self.hands[d].flex;
        self.segment(
            c,
            n,
            [Some(key), None],
            [(0.0, 0.75), (0.0, 1.0)],
            &move |t, _s, p| {
                let mut p = *p;
                let u = min_jerk((t - 0.78) / 0.22);
                for f in p[d].flex.iter_mut() {
                    *f += (0.15 - *f) * u;
                }
                p
            },
        );
        self.obj.held = None;
        Ok(())
    }

    /// Open/close: the dominant hand presents the object, the other hand twists the cap
    /// (or, for chips, pulls the lid) on top of it.
    fn twist(&mut self, verb: &str) -> Result<()> {
        let c = self.class(&format!("{verb} {}", self.label))?;
        let n = self.n([2.0, 4.0]);
        let d = self.dom;
        let o = self.other();
        let work = self.work_pose(90.0, 0.0);
        // Object centre once the dominant hand is at its work pose.
        let (h, p, q) = self.obj.held.unwrap_or((d, V3::zeros(), Q::identity()));
        let _ = h;
        let centre = work.wrist + work.rot * p;
        let obj_rot = work.rot * q;
        let top = centre + obj_rot * V3::new(0.0, self.size.y * 0.5 + 35.0, 0.0);
        let cap = HandPose {
            wrist: top + V3::new(-self.side(d) * 10.0, 20.0, -60.0),
            rot: orient(0.0, 0.9, 0.0),
            flex: [0.55, 0.6, 0.6, 0.55, 0.5],
        };
        let sign = if verb == "open" { 1.0 } else { -1.0 };
        let chips = self.label == "chips";
        let (f, a) = (
            self.style.twist_f * self.rng.random_range(0.9..1.1),
            self.style.twist_a,
        );
        self.segment(
            c,
            n,
            [Some(work), Some(cap)],
            [(0.0, 0.3), (0.1, 0.4)],
            &move |t, s, p| {
                let mut p = *p;
                let env = envelope((t - 0.35) / 0.65, 0.15);
                if t > 0.35 {
                    if chips {
                        // Peel the lid: up and toward the body, opening (or back, closing).
                        let u = if sign > 0.0 {
                            min_jerk((t - 0.4) / 0.5)
                        } else {
                            1.0 - min_jerk((t - 0.4) / 0.5)
                        };
                        p[o].wrist += V3::new(0.0, 45.0 * u, -35.0 * u)
                            + V3::new(0.0, 5.0 * (2.0 * PI * f * s).sin() * env, 0.0);
                    } else {
                        let ang = sign * a * env * (2.0 * PI * f * s).sin().max(-0.3);
                        p[o].rot = Q::from_axis_angle(&V3::y_axis(), ang) * p[o].rot;
                        p[o].flex[0] += 0.15 * env * (2.0 * PI * f * s).cos();
                    }
                }
                p
            },
        );
        Ok(())
    }

    fn pour(&mut self) -> Result<()> {
        let c = self.class(&format!("pour {}", self.label))?;
        let n = self.n([2.5, 4.5]);
        let d = self.dom;
        let work = self.work_pose(150.0, 0.0);
        let angle = self.style.pour_angle * self.rng.random_range(0.9..1.1);
        let side = self.side(d);
        self.segment(
            c,
            n,
            [Some(work), None],
            [(0.0, 0.25), (0.0, 1.0)],
            &move |t, s, p| {
                let mut p = *p;
                let tilt = envelope((t - 0.2) / 0.8, 0.3)
                    * angle
                    * (1.0 + 0.08 * (2.0 * PI * 0.4 * s).sin());
                p[d].rot = Q::from_axis_angle(&V3::z_axis(), side * tilt) * p[d].rot;
                p
            },
        );
        Ok(())
    }

    /// The centre of the held box's top face when the holding hand is at `work`.
    fn held_top(&self, work: &HandPose) -> V3 {
        let (_, p, q) = self
            .obj
            .held
            .unwrap_or((self.dom, V3::zeros(), Q::identity()));
        let centre = work.wrist + work.rot * p;
        centre + (work.rot * q) * V3::new(0.0, self.size.y * 0.5, 0.0)
    }

    /// Take out / put in: the other hand reaches into the open top of the held box and
    /// pinches something out of it (or drops it in).
    fn container(&mut self, verb: &str) -> Result<()> {
        let c = self.class(&format!("{verb} {}", self.label))?;
        let n = self.n([2.0, 3.5]);
        let o = self.other();
        let work = self.work_pose(60.0, 0.35);
        let top = self.held_top(&work);
        let inside = HandPose {
            wrist: top + V3::new(0.0, 40.0, -70.0),
            rot: orient(0.0, 1.1, 0.0),
            flex: [0.6, 0.7, 0.85, 0.9, 0.9],
        };
        let outside = HandPose {
            wrist: top + V3::new(self.side(o) * 140.0, 110.0, -90.0),
            rot: orient(0.0, 0.6, 0.0),
            flex: [0.6, 0.7, 0.85, 0.9, 0.9],
        };
        let out = verb == "take out";
        let start_o = self.hands[o];
        // Phase 1 (first half): presenting hand to work pose; other hand to the opening
        // (take out) or to a point above and aside (put in). Phase 2: the reverse path.
        let first = if out { inside } else { outside };
        let second = if out { outside } else { inside };
        let n1 = n / 2;
        self.segment(
            c,
            n1,
            [Some(work), Some(first)],
            [(0.0, 0.6), (0.0, 1.0)],
            &|_t, _s, p| *p,
        );
        let _ = start_o;
        let mut dip = second;
        if !out {
            dip.flex = [0.25; 5];
        }
        self.segment(
            c,
            n - n1,
            [None, Some(dip)],
            [(0.0, 1.0), (0.1, 0.9)],
            &move |t, _s, p| {
                let mut p = *p;
                // Dip into the opening before leaving it (take out) / after arriving (put in).
                let bump = if out {
                    (PI * (t / 0.3).min(1.0)).sin()
                } else {
                    (PI * ((t - 0.7) / 0.3).clamp(0.0, 1.0)).sin()
                };
                p[o].wrist.y -= 30.0 * bump;
                p
            },
        );
        Ok(())
    }

    /// Put in (cocoa, cappuccino: the novel variant): the other hand empties a sachet into
    /// the held box. It comes over the opening pinched, stays there and shakes the sachet by
    /// flicking the wrist back and forth, then leaves. Unlike the known put in (one reach with
    /// a dip and the fingers opening), the hand does not travel while the fingers oscillate
    /// about the wrist.
    fn empty_into(&mut self) -> Result<()> {
        let c = self.class(&format!("put in {}", self.label))?;
        let n = self.n([2.5, 4.0]);
        let o = self.other();
        let work = self.work_pose(60.0, 0.35);
        let top = self.held_top(&work);
        let over = HandPose {
            wrist: top + V3::new(self.side(o) * 30.0, 70.0, -60.0),
            rot: orient(0.0, 1.0, self.side(o) * 0.6),
            flex: [0.7, 0.75, 0.85, 0.9, 0.9],
        };
        let back = self.rest[o];
        let (f, a) = (
            self.style.shake_f * self.rng.random_range(0.9..1.1),
            self.style.shake_a * self.rng.random_range(0.9..1.1),
        );
        let n1 = (n * 3) / 4;
        self.segment(
            c,
            n1,
            [Some(work), Some(over)],
            [(0.0, 0.3), (0.0, 0.35)],
            &move |t, s, p| {
                let mut p = *p;
                let env = envelope((t - 0.35) / 0.65, 0.2);
                // Wrist flexion/extension: the fingers swing about the wrist.
                let flick = a * env * (2.0 * PI * f * s).sin();
                p[o].rot *= Q::from_axis_angle(&V3::x_axis(), flick);
                p
            },
        );
        let mut leave = back;
        leave.flex = self.hands[o].flex;
        self.segment(
            c,
            n - n1,
            [None, Some(leave)],
            [(0.0, 1.0), (0.0, 1.0)],
            &|_t, _s, p| *p,
        );
        Ok(())
    }

    fn read(&mut self) -> Result<()> {
        let c = self.class(&format!("read {}", self.label))?;
        let n = self.n([3.0, 6.0]);
        let d = self.dom;
        let o = self.other();
        // Raise the object toward the face, tipped up so its face looks at the camera.
        let mut work = self.work_pose(160.0, 0.0);
        work.rot = Q::from_axis_angle(&V3::x_axis(), -0.8) * work.rot;
        work.wrist.z -= 40.0;
        let book = self.label == "book";
        let mirror = HandPose {
            wrist: V3::new(-work.wrist.x, work.wrist.y, work.wrist.z),
            rot: orient(0.0, -0.8, -self.side(o) * PI / 2.0),
            flex: [0.4, 0.45, 0.45, 0.45, 0.45],
        };
        let f = self.style.read_f;
        self.segment(
            c,
            n,
            [Some(work), if book { Some(mirror) } else { None }],
            [(0.0, 0.3), (0.0, 0.3)],
            &move |t, s, p| {
                let mut p = *p;
                let env = envelope((t - 0.25) / 0.75, 0.2);
                let yaw = 0.35 * env * (2.0 * PI * f * s).sin();
                p[d].rot = Q::from_axis_angle(&V3::y_axis(), yaw) * p[d].rot;
                if book {
                    // A page turn: the free hand sweeps across once in the middle.
                    let u = envelope((t - 0.45) / 0.3, 0.5);
                    p[o].wrist.x += -70.0 * u * if o == 1 { 1.0 } else { -1.0 };
                }
                p
            },
        );
        Ok(())
    }

    /// Rhythmic finger closing (squeeze: all fingers; spray: the index finger).
    fn finger_rhythm(&mut self, action: &str, index_only: bool) -> Result<()> {
        let c = self.class(action)?;
        let n = self.n([2.0, 4.0]);
        let d = self.dom;
        let mut work = self.work_pose(120.0, if index_only { 0.0 } else { 2.6 });
        if index_only {
            work.wrist.z += 80.0;
        }
        let (f, a) = if index_only {
            (self.style.spray_f, self.style.spray_a)
        } else {
            (self.style.squeeze_f, self.style.squeeze_a)
        };
        self.segment(
            c,
            n,
            [Some(work), None],
            [(0.0, 0.25), (0.0, 1.0)],
            &move |t, s, p| {
                let mut p = *p;
                let env = envelope((t - 0.2) / 0.8, 0.1);
                let pulse = 0.5 * (1.0 - (2.0 * PI * f * s).cos());
                if index_only {
                    p[d].flex[1] = (0.15 + a * pulse * env + 0.1).min(1.0);
                } else {
                    for k in 0..5 {
                        p[d].flex[k] = (p[d].flex[k] + a * pulse * env).min(1.0);
                    }
                }
                p
            },
        );
        Ok(())
    }

    /// Apply: the product goes onto the other hand (lotion: squeezed into the palm; spray:
    /// aimed at the forearm), then that hand rubs it in.
    fn apply(&mut self) -> Result<()> {
        let c = self.class(&format!("apply {}", self.label))?;
        let n = self.n([3.0, 5.0]);
        let d = self.dom;
        let o = self.other();
        let palm_up = HandPose {
            wrist: V3::new(self.side(o) * 30.0, self.table_y + 120.0, 320.0),
            rot: orient(0.0, 0.0, PI),
            flex: [0.3; 5],
        };
        let mut work = self.work_pose(200.0, if self.label == "lotion" { 2.8 } else { 0.0 });
        work.wrist.x = palm_up.wrist.x - self.side(o) * 20.0;
        let (f, r) = (self.style.rub_f, self.style.rub_r);
        let lotion = self.label == "lotion";
        let back = self.rest[d];
        self.segment(
            c,
            n,
            [Some(work), Some(palm_up)],
            [(0.0, 0.3), (0.0, 0.3)],
            &move |t, s, p| {
                let mut p = *p;
                let squeeze = envelope((t - 0.3) / 0.2, 0.4);
                if lotion {
                    for k in 0..5 {
                        p[d].flex[k] = (p[d].flex[k] + 0.25 * squeeze).min(1.0);
                    }
                } else {
                    p[d].flex[1] = (p[d].flex[1] + 0.5 * squeeze).min(1.0);
                }
                if t > 0.5 {
                    // Rubbing: the receiving hand circles while the holding hand moves away.
                    let u = min_jerk((t - 0.5) / 0.2);
                    p[d].wrist += (back.wrist - p[d].wrist) * 0.4 * u;
                    let w = 2.0 * PI * f * s;
                    let env = envelope((t - 0.5) / 0.5, 0.2);
                    p[o].wrist += V3::new(r * w.cos(), 5.0 * (2.0 * w).sin(), r * w.sin()) * env;
                }
                p
            },
        );
        Ok(())
    }
}

pub(crate) fn simulate(
    cfg: &SynthConfig,
    subject: &SubjectParams,
    spec: &TakeSpec,
    rng: &mut ChaCha8Rng,
) -> Result<SimTake> {
    let layout = Layout::h2o();
    let style = Style::draw(cfg, subject);
    let s = subject.scale;
    let label = spec.task.clone();
    let size = size_of(&label);
    let table_y = -430.0 + rng.random_range(-40.0..40.0);
    let dom = if subject.left_handed { 0 } else { 1 };
    let rest = [0usize, 1].map(|h| {
        let side = if h == 1 { 1.0 } else { -1.0 };
        HandPose {
            wrist: V3::new(side * 170.0 * s, table_y + 25.0, 290.0 * s),
            rot: orient(-side * 0.25, 0.1, 0.0),
            flex: [0.25, 0.3, 0.32, 0.35, 0.38],
        }
    });
    let obj = ObjState {
        centre: V3::new(
            rng.random_range(-60.0..60.0),
            table_y + size.y * 0.5,
            rng.random_range(390.0..450.0),
        ),
        rot: Q::from_axis_angle(&V3::y_axis(), rng.random_range(-0.4..0.4)),
        held: None,
    };
    let tempo = subject.tempo * rng.random_range(0.93..1.07);
    let mut srng = ChaCha8Rng::seed_from_u64(rng.random());
    let mut sim = Sim {
        hands: rest,
        obj,
        size,
        label: label.clone(),
        rest,
        dom,
        table_y,
        style: &style,
        tempo,
        rng: &mut srng,
        layout: &layout,
        out_hands: vec![],
        out_obj: vec![],
        labels: vec![],
    };
    let gap = cfg.gap_s;
    let edge = [gap[0] + 0.5, gap[1] + 1.0];
    sim.background(edge)?;
    let novel = spec.novel_variant;
    let l = label.as_str();
    sim.grab()?;
    sim.background(gap)?;
    match l {
        "book" => {
            if novel {
                sim.read()?;
                sim.background(gap)?;
            } else {
                sim.place()?;
                sim.background(gap)?;
                sim.grab()?;
                sim.background(gap)?;
            }
        }
        "espresso" => {
            if novel {
                sim.read()?;
                sim.background(gap)?;
            }
            sim.container("take out")?;
            sim.background(gap)?;
            sim.container("put in")?;
            sim.background(gap)?;
        }
        "lotion" => {
            sim.twist("open")?;
            sim.background(gap)?;
            if novel {
                sim.finger_rhythm("squeeze lotion", false)?;
                sim.background(gap)?;
                sim.apply()?;
                sim.background(gap)?;
            }
            sim.twist("close")?;
            sim.background(gap)?;
        }
        "spray" => {
            if novel {
                sim.finger_rhythm("spray spray", true)?;
                sim.background(gap)?;
                sim.apply()?;
                sim.background(gap)?;
            } else {
                sim.place()?;
                sim.background(gap)?;
                sim.grab()?;
                sim.background(gap)?;
            }
        }
        "milk" => {
            sim.twist("open")?;
            sim.background(gap)?;
            sim.pour()?;
            sim.background(gap)?;
            sim.twist("close")?;
            sim.background(gap)?;
        }
        "cocoa" | "cappuccino" => {
            sim.container("take out")?;
            sim.background(gap)?;
            if novel {
                sim.empty_into()?;
                sim.background(gap)?;
            }
        }
        "chips" => {
            sim.twist("open")?;
            sim.background(gap)?;
            sim.container("take out")?;
            sim.background(gap)?;
            sim.twist("close")?;
            sim.background(gap)?;
        }
        other => return Err(Error::Config(format!("synth: unknown h2o task `{other}`"))),
    }
    sim.place()?;
    sim.background(edge)?;

    let mut labels = sim.labels.clone();
    let (hands, objs) = (
        std::mem::take(&mut sim.out_hands),
        std::mem::take(&mut sim.out_obj),
    );
    drop(sim);
    let cam = Camera::draw(cfg, rng);
    let mut frames = Vec::with_capacity(hands.len());
    for (i, (hp, (c, q))) in hands.iter().zip(objs.iter()).enumerate() {
        let t = i as f64 / FPS;
        let (cam_pos, cam_rot) = cam.at(t);
        let to_cam = |p: V3| {
            let v = cam_rot.inverse() * (p - cam_pos);
            [v.x, -v.y, v.z]
        };
        let mut joints = Vec::with_capacity(42);
        for (h, pose) in hp.iter().enumerate() {
            joints.extend(
                hand_joints(pose, if h == 1 { 1.0 } else { -1.0 }, &style.fingers)
                    .into_iter()
                    .map(to_cam),
            );
        }
        let corners: Vec<[f64; 3]> = (0..8)
            .map(|k| {
                let b = [
                    ((k >> 2) & 1) as f64 - 0.5,
                    ((k >> 1) & 1) as f64 - 0.5,
                    (k & 1) as f64 - 0.5,
                ];
                to_cam(c + q * V3::new(b[0] * size.x, b[1] * size.y, b[2] * size.z))
            })
            .collect();
        frames.push(SimFrame {
            conf: vec![1.0; joints.len()],
            joints,
            objects: vec![SimObject {
                label: label.clone(),
                instance: 0,
                centre: to_cam(*c),
                corners,
            }],
        });
    }
    let mut nrng = ChaCha8Rng::seed_from_u64(rng.random());
    add_joint_nuisance(&mut frames, subject.noise_mm, cfg, &mut nrng);
    add_object_nuisance(&mut frames, subject.noise_mm, cfg, &mut nrng);
    jitter_labels(&mut labels, cfg.label_jitter, &mut nrng);
    Ok(SimTake { frames, labels })
}

/// The head-mounted camera: pitched down at the table, drifting with the head.
struct Camera {
    pitch: f64,
    yaw: f64,
    amp: f64,
    phase: [f64; 4],
}

impl Camera {
    fn draw(cfg: &SynthConfig, rng: &mut ChaCha8Rng) -> Camera {
        Camera {
            pitch: rng.random_range(0.6..0.85),
            yaw: rng.random_range(-0.08..0.08),
            amp: cfg.camera_motion,
            phase: [
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
            ],
        }
    }
    fn at(&self, t: f64) -> (V3, Rotation3<f64>) {
        let a = self.amp;
        let pos = V3::new(
            8.0 * a * (0.3 * t + self.phase[0]).sin(),
            5.0 * a * (0.45 * t + self.phase[1]).sin(),
            6.0 * a * (0.25 * t + self.phase[2]).sin(),
        );
        let yaw = self.yaw + 0.04 * a * (0.2 * t + self.phase[3]).sin();
        let pitch = self.pitch + 0.03 * a * (0.35 * t + self.phase[0]).sin();
        // Rotating about +x by `pitch` turns the forward axis down toward the table.
        (
            pos,
            Rotation3::from_axis_angle(&V3::y_axis(), yaw)
                * Rotation3::from_axis_angle(&V3::x_axis(), pitch),
        )
    }
}

/// The 21 joints of a hand (wrist, then thumb, index, middle, ring, little; 4 each) in mm.
/// Local frame: r (across the palm, +x when palm down), u (toward the fingers), n (out of
/// the palm); `side` = +1 right hand (thumb toward −r), −1 left.
fn hand_joints(p: &HandPose, side: f64, scale: &[f64; 5]) -> Vec<V3> {
    let to_world = |a: f64, b: f64, c: f64| p.wrist + p.rot * V3::new(a, -c, b);
    let mut out = Vec::with_capacity(21);
    out.push(p.wrist);
    // Thumb: CMC, MCP, IP, tip; it swings across the palm (opposes) as it flexes.
    let ft = p.flex[0];
    let mut q = V3::new(-side * 20.0, 25.0, 10.0) * scale[0];
    out.push(to_world(q.x, q.y, q.z));
    for (j, l) in [40.0, 32.0, 28.0].iter().enumerate() {
        let k = (j + 1) as f64 / 3.0;
        let dir = V3::new(
            -side * 0.75 * (1.0 - 0.8 * ft * k),
            0.6 + 0.2 * ft * k,
            0.15 + 0.9 * ft * k,
        )
        .normalize();
        q += dir * (*l * scale[0]);
        out.push(to_world(q.x, q.y, q.z));
    }
    let bases = [(-22.0, 88.0), (-3.0, 92.0), (15.0, 87.0), (30.0, 78.0)];
    let bones = [
        [40.0, 25.0, 20.0],
        [45.0, 28.0, 22.0],
        [42.0, 26.0, 21.0],
        [33.0, 20.0, 18.0],
    ];
    let spread = [-0.12, -0.03, 0.06, 0.15];
    for f in 0..4 {
        let sc = scale[f + 1];
        let flex = p.flex[f + 1];
        let mut q = V3::new(side * bases[f].0, bases[f].1, 0.0) * sc;
        out.push(to_world(q.x, q.y, q.z));
        let mut ang: f64 = 0.0;
        for (j, l) in bones[f].iter().enumerate() {
            ang += flex * [1.3, 1.65, 1.1][j];
            let lat = side * spread[f] * (1.0 - flex);
            let dir = V3::new(lat, ang.cos(), ang.sin()).normalize();
            q += dir * (*l * sc);
            out.push(to_world(q.x, q.y, q.z));
        }
    }
    out
}
