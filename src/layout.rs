//! Graph layouts: which node is which, how nodes are joined, and the class lists.
//!
//! Two layouts ship: `bimacs` (12 body joints + 14 object centres, 14 actions) and `h2o`
//! (2 × 21 hand joints + 8 object-box corners, 37 actions). Everything downstream takes the
//! node count, the class list and the novel classes from a [`Layout`]; nothing assumes 26 nodes.

use crate::error::{Error, Result};

/// How object nodes are filled from `owas_msgs/Objects`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ObjectNodes {
    /// One node per object class, holding that class's centre (Bimacs). Absent → zeros.
    Centres { classes: Vec<String> },
    /// The 8 corners of the one manipulated object's box (H2O); `classes` are the object
    /// labels that may fill them.
    BoxCorners { classes: Vec<String> },
}

impl ObjectNodes {
    /// Object class labels this layout knows.
    pub fn classes(&self) -> &[String] {
        match self {
            ObjectNodes::Centres { classes } | ObjectNodes::BoxCorners { classes } => classes,
        }
    }
    /// Number of graph nodes the objects occupy.
    pub fn num_nodes(&self) -> usize {
        match self {
            ObjectNodes::Centres { classes } => classes.len(),
            ObjectNodes::BoxCorners { .. } => 8,
        }
    }
}

/// A skeleton + object graph with its action classes.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Name used in configs and model files (`bimacs`, `h2o`).
    pub name: String,
    /// Node names in graph order: joints first, then object nodes.
    pub node_names: Vec<String>,
    /// Number of skeleton joints (the first nodes).
    pub num_joints: usize,
    /// How the remaining nodes come from object messages.
    pub objects: ObjectNodes,
    /// Inward edges (child → parent), node indices.
    pub inward: Vec<(usize, usize)>,
    /// Action class names, index = class id.
    pub class_names: Vec<String>,
    /// Default novel (test-only) classes.
    pub novel_classes: Vec<usize>,
    /// Nominal frame rate of the layout's data.
    pub fps: f64,
    /// Coordinate unit of the data (`mm` or `m`).
    pub unit: &'static str,
}

/// The 12 Bimacs body joints, in node order.
pub const BIMACS_JOINTS: [&str; 12] = [
    "Nose",
    "Neck",
    "RShoulder",
    "RElbow",
    "RWrist",
    "MidHip",
    "RHip",
    "LHip",
    "REye",
    "LEye",
    "REar",
    "LEar",
];
/// The 14 Bimacs object classes, in node order (nodes 12..25).
pub const BIMACS_OBJECTS: [&str; 14] = [
    "bowl",
    "knife",
    "screwdriver",
    "cuttingboard",
    "whisk",
    "hammer",
    "bottle",
    "cup",
    "banana",
    "cereals",
    "sponge",
    "woodenwedge",
    "saw",
    "harddrive",
];
/// The 14 Bimacs actions.
pub const BIMACS_ACTIONS: [&str; 14] = [
    "idle", "approach", "retreat", "lift", "place", "hold", "pour", "cut", "hammer", "saw", "stir",
    "screw", "drink", "wipe",
];
const BIMACS_INWARD: [(usize, usize); 11] = [
    (4, 3),
    (3, 2),
    (2, 1),
    (0, 1),
    (5, 1),
    (6, 5),
    (7, 5),
    (10, 8),
    (8, 0),
    (11, 9),
    (9, 0),
];

/// The 21 hand keypoints of one H2O hand.
pub const HAND_JOINTS: [&str; 21] = [
    "Wrist", "Thumb1", "Thumb2", "Thumb3", "Thumb4", "Index1", "Index2", "Index3", "Index4",
    "Middle1", "Middle2", "Middle3", "Middle4", "Ring1", "Ring2", "Ring3", "Ring4", "Little1",
    "Little2", "Little3", "Little4",
];
/// H2O object classes (without background).
pub const H2O_OBJECTS: [&str; 8] = [
    "book",
    "espresso",
    "lotion",
    "spray",
    "milk",
    "cocoa",
    "chips",
    "cappuccino",
];
/// The 37 H2O actions (0 = background).
pub const H2O_ACTIONS: [&str; 37] = [
    "background",
    "grab book",
    "grab espresso",
    "grab lotion",
    "grab spray",
    "grab milk",
    "grab cocoa",
    "grab chips",
    "grab cappuccino",
    "place book",
    "place espresso",
    "place lotion",
    "place spray",
    "place milk",
    "place cocoa",
    "place chips",
    "place cappuccino",
    "open lotion",
    "open milk",
    "open chips",
    "close lotion",
    "close milk",
    "close chips",
    "pour milk",
    "take out espresso",
    "take out cocoa",
    "take out chips",
    "take out cappuccino",
    "put in espresso",
    "put in cocoa",
    "put in cappuccino",
    "apply lotion",
    "apply spray",
    "read book",
    "read espresso",
    "spray spray",
    "squeeze lotion",
];
const HAND_BONES: [(usize, usize); 20] = [
    (1, 0),
    (2, 1),
    (3, 2),
    (4, 3),
    (5, 0),
    (6, 5),
    (7, 6),
    (8, 7),
    (9, 0),
    (10, 9),
    (11, 10),
    (12, 11),
    (13, 0),
    (14, 13),
    (15, 14),
    (16, 15),
    (17, 0),
    (18, 17),
    (19, 18),
    (20, 19),
];
/// First object node of the H2O layout.
pub const H2O_OBJ_START: usize = 42;

impl Layout {
    /// The layout registered under `name` (`bimacs` or `h2o`).
    pub fn by_name(name: &str) -> Result<Layout> {
        match name {
            "bimacs" => Ok(Self::bimacs()),
            "h2o" => Ok(Self::h2o()),
            other => Err(Error::UnknownLayout(other.to_string())),
        }
    }

    /// Names of every registered layout.
    pub fn names() -> &'static [&'static str] {
        &["bimacs", "h2o"]
    }

    /// The KIT Bimanual Actions layout (26 nodes).
    pub fn bimacs() -> Layout {
        let mut node_names: Vec<String> = BIMACS_JOINTS.iter().map(|s| s.to_string()).collect();
        node_names.extend(BIMACS_OBJECTS.iter().map(|s| s.to_string()));
        Layout {
            name: "bimacs".into(),
            node_names,
            num_joints: 12,
            objects: ObjectNodes::Centres {
                classes: BIMACS_OBJECTS.iter().map(|s| s.to_string()).collect(),
            },
            inward: BIMACS_INWARD.to_vec(),
            class_names: BIMACS_ACTIONS.iter().map(|s| s.to_string()).collect(),
            novel_classes: vec![11, 12, 13],
            fps: 15.0,
            unit: "mm",
        }
    }

    /// The H2O two-hands-and-object layout (50 nodes).
    pub fn h2o() -> Layout {
        let mut node_names = Vec::with_capacity(50);
        for side in ["L", "R"] {
            node_names.extend(HAND_JOINTS.iter().map(|j| format!("{side}{j}")));
        }
        node_names.extend((0..8).map(|k| format!("ObjCorner{k}")));
        let mut inward: Vec<(usize, usize)> = HAND_BONES.to_vec();
        inward.extend(HAND_BONES.iter().map(|&(i, j)| (i + 21, j + 21)));
        // Box edges join corners whose bit patterns differ in one bit; inward points from the
        // higher to the lower corner index.
        for a in 0..8usize {
            for b in (a + 1)..8 {
                if (a ^ b).count_ones() == 1 {
                    inward.push((H2O_OBJ_START + b, H2O_OBJ_START + a));
                }
            }
        }
        Layout {
            name: "h2o".into(),
            node_names,
            num_joints: 42,
            objects: ObjectNodes::BoxCorners {
                classes: H2O_OBJECTS.iter().map(|s| s.to_string()).collect(),
            },
            inward,
            class_names: H2O_ACTIONS.iter().map(|s| s.to_string()).collect(),
            novel_classes: (29..37).collect(),
            fps: 30.0,
            unit: "m",
        }
    }

    /// Number of graph nodes V.
    pub fn num_nodes(&self) -> usize {
        self.node_names.len()
    }

    /// Number of action classes (known and novel together).
    pub fn num_classes(&self) -> usize {
        self.class_names.len()
    }

    /// Classes seen in training: every class that is not novel, in id order.
    pub fn known_classes(&self) -> Vec<usize> {
        (0..self.num_classes())
            .filter(|c| !self.novel_classes.contains(c))
            .collect()
    }

    /// The 3-subset spatial partition `[3, V, V]` (row-major): identity, column-normalised
    /// inward, column-normalised outward. An edge (i, j) sets M[j][i] = 1.
    pub fn partition(&self) -> Vec<f32> {
        let v = self.num_nodes();
        let mut a = vec![0f32; 3 * v * v];
        for i in 0..v {
            a[i * v + i] = 1.0;
        }
        let mut fill = |k: usize, edges: &mut dyn Iterator<Item = (usize, usize)>| {
            let mut m = vec![0f64; v * v];
            for (i, j) in edges {
                m[j * v + i] = 1.0;
            }
            for col in 0..v {
                let s: f64 = (0..v).map(|r| m[r * v + col]).sum();
                if s > 0.0 {
                    for r in 0..v {
                        a[k * v * v + r * v + col] = (m[r * v + col] / s) as f32;
                    }
                }
            }
        };
        fill(1, &mut self.inward.iter().copied());
        fill(2, &mut self.inward.iter().map(|&(i, j)| (j, i)));
        a
    }

    /// Class id of `name`, if the layout has it.
    pub fn class_id(&self, name: &str) -> Option<usize> {
        self.class_names.iter().position(|c| c == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes() {
        let b = Layout::bimacs();
        assert_eq!(b.num_nodes(), 26);
        assert_eq!(b.num_classes(), 14);
        assert_eq!(b.known_classes().len(), 11);
        let h = Layout::h2o();
        assert_eq!(h.num_nodes(), 50);
        assert_eq!(h.num_classes(), 37);
        assert_eq!(h.inward.len(), 52);
        assert_eq!(h.novel_classes, (29..37).collect::<Vec<_>>());
    }

    #[test]
    fn partition_columns_sum_to_one_or_zero() {
        for l in [Layout::bimacs(), Layout::h2o()] {
            let v = l.num_nodes();
            let a = l.partition();
            for k in 1..3 {
                for c in 0..v {
                    let s: f32 = (0..v).map(|r| a[k * v * v + r * v + c]).sum();
                    assert!(
                        s.abs() < 1e-6 || (s - 1.0).abs() < 1e-6,
                        "{} k={k} col={c} sum={s}",
                        l.name
                    );
                }
            }
        }
    }

    #[test]
    fn unknown_layout_is_an_error() {
        assert!(Layout::by_name("coco").is_err());
    }
}
