//! Rust mirrors of the standard ROS 2 (Jazzy) messages the node speaks besides its own: it
//! publishes `visualization_msgs/MarkerArray` (for RViz and Foxglove) and
//! `diagnostic_msgs/DiagnosticArray` (for `/diagnostics`), and reads skeletons from body
//! trackers as `tf2_msgs/TFMessage` or `visualization_msgs/MarkerArray` and object centres as
//! `geometry_msgs/PoseArray` (see [`crate::ros::sources`]). Field order follows the Jazzy
//! `.msg` files exactly, because CDR is positional; they travel through the same
//! [`crate::msg::cdr`] and [`RosMessage`] machinery as the project's own messages.

use serde::{Deserialize, Serialize};

use crate::msg::{Header, Point, RosMessage, Time};

/// `builtin_interfaces/Duration`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Duration {
    pub sec: i32,
    pub nanosec: u32,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    /// The identity rotation (the `.msg` default `w = 1`).
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`: the pose of `child_frame_id` in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/TFMessage`: what `/tf` carries.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `geometry_msgs/PoseArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseArray {
    pub header: Header,
    pub poses: Vec<Pose>,
}

/// `std_msgs/ColorRGBA`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ColorRGBA {
    pub r: f32,
    pub g: f32,
    pub b: f32,
    pub a: f32,
}

/// `sensor_msgs/CompressedImage` (only present in `Marker` as an unused texture).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

/// `visualization_msgs/UVCoordinate`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct UVCoordinate {
    pub u: f32,
    pub v: f32,
}

/// `visualization_msgs/MeshFile`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MeshFile {
    pub filename: String,
    pub data: Vec<u8>,
}

/// `visualization_msgs/Marker` (Jazzy layout, with texture and mesh fields).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Marker {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    /// One of the `Marker::*` shape constants.
    #[serde(rename = "type")]
    pub type_: i32,
    /// `Marker::ADD`, `DELETE` or `DELETEALL`.
    pub action: i32,
    pub pose: Pose,
    pub scale: Vector3,
    pub color: ColorRGBA,
    pub lifetime: Duration,
    pub frame_locked: bool,
    pub points: Vec<Point>,
    pub colors: Vec<ColorRGBA>,
    pub texture_resource: String,
    pub texture: CompressedImage,
    pub uv_coordinates: Vec<UVCoordinate>,
    pub text: String,
    pub mesh_resource: String,
    pub mesh_file: MeshFile,
    pub mesh_use_embedded_materials: bool,
}

impl Marker {
    /// Shape: a list of spheres at `points`.
    pub const SPHERE_LIST: i32 = 7;
    /// Shape: camera-facing text.
    pub const TEXT_VIEW_FACING: i32 = 9;
    /// Action: add or modify.
    pub const ADD: i32 = 0;
    /// Action: delete every marker of the namespace.
    pub const DELETEALL: i32 = 3;
}

/// `visualization_msgs/MarkerArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MarkerArray {
    pub markers: Vec<Marker>,
}

/// `diagnostic_msgs/KeyValue`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/DiagnosticStatus`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// `OK`, `WARN`, `ERROR` or `STALE`.
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    /// Level: all well.
    pub const OK: u8 = 0;
    /// Level: degraded (input rejected or skipped).
    pub const WARN: u8 = 1;
    /// Level: failing (inference errors).
    pub const ERROR: u8 = 2;
    /// Level: no recent input.
    pub const STALE: u8 = 3;
}

/// `rosgraph_msgs/Clock`: the simulated time `ros2 bag play --clock` publishes on `/clock`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Clock {
    /// The current simulated time.
    pub clock: Time,
}

/// `diagnostic_msgs/DiagnosticArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// The Jazzy `.msg` texts of the types above (comments dropped), for the bag schemas.
fn definition(type_name: &str) -> Option<&'static str> {
    Some(match type_name {
        "builtin_interfaces/msg/Duration" => "int32 sec\nuint32 nanosec\n",
        "geometry_msgs/msg/Quaternion" => "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
        "geometry_msgs/msg/Pose" => "Point position\nQuaternion orientation\n",
        "geometry_msgs/msg/Vector3" => "float64 x\nfloat64 y\nfloat64 z\n",
        "geometry_msgs/msg/Transform" => "Vector3 translation\nQuaternion rotation\n",
        "geometry_msgs/msg/TransformStamped" => {
            "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
        }
        "tf2_msgs/msg/TFMessage" => "geometry_msgs/TransformStamped[] transforms\n",
        "geometry_msgs/msg/PoseArray" => "std_msgs/Header header\nPose[] poses\n",
        "std_msgs/msg/ColorRGBA" => "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
        "sensor_msgs/msg/CompressedImage" => "std_msgs/Header header\nstring format\nuint8[] data\n",
        "visualization_msgs/msg/UVCoordinate" => "float32 u\nfloat32 v\n",
        "visualization_msgs/msg/MeshFile" => "string filename\nuint8[] data\n",
        "visualization_msgs/msg/Marker" => concat!(
            "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n",
            "int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n",
            "int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n",
            "int32 ARROW_STRIP=12\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n",
            "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n",
            "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n",
            "builtin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\n",
            "std_msgs/ColorRGBA[] colors\nstring texture_resource\n",
            "sensor_msgs/CompressedImage texture\nUVCoordinate[] uv_coordinates\nstring text\n",
            "string mesh_resource\nMeshFile mesh_file\nbool mesh_use_embedded_materials\n",
        ),
        "visualization_msgs/msg/MarkerArray" => "Marker[] markers\n",
        "diagnostic_msgs/msg/KeyValue" => "string key\nstring value\n",
        "diagnostic_msgs/msg/DiagnosticStatus" => concat!(
            "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n",
            "byte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n",
        ),
        "rosgraph_msgs/msg/Clock" => "builtin_interfaces/Time clock\n",
        "diagnostic_msgs/msg/DiagnosticArray" => {
            "std_msgs/Header header\nDiagnosticStatus[] status\n"
        }
        other => return crate::msg::definition(other),
    })
}

/// The rosbag2-convention schema of one of the types above (or of an owas message).
pub fn schema_text(type_name: &str) -> Option<String> {
    crate::msg::schema_text_with(type_name, definition)
}

macro_rules! std_message {
    ($($t:ty => $name:literal),* $(,)?) => {
        $(impl RosMessage for $t {
            const TYPE_NAME: &'static str = $name;
            fn schema_text() -> String {
                schema_text(Self::TYPE_NAME).unwrap_or_default()
            }
        })*
    };
}

std_message! {
    Duration => "builtin_interfaces/msg/Duration",
    Quaternion => "geometry_msgs/msg/Quaternion",
    Pose => "geometry_msgs/msg/Pose",
    Vector3 => "geometry_msgs/msg/Vector3",
    Transform => "geometry_msgs/msg/Transform",
    TransformStamped => "geometry_msgs/msg/TransformStamped",
    TFMessage => "tf2_msgs/msg/TFMessage",
    PoseArray => "geometry_msgs/msg/PoseArray",
    ColorRGBA => "std_msgs/msg/ColorRGBA",
    CompressedImage => "sensor_msgs/msg/CompressedImage",
    UVCoordinate => "visualization_msgs/msg/UVCoordinate",
    MeshFile => "visualization_msgs/msg/MeshFile",
    Marker => "visualization_msgs/msg/Marker",
    MarkerArray => "visualization_msgs/msg/MarkerArray",
    KeyValue => "diagnostic_msgs/msg/KeyValue",
    DiagnosticStatus => "diagnostic_msgs/msg/DiagnosticStatus",
    DiagnosticArray => "diagnostic_msgs/msg/DiagnosticArray",
    Clock => "rosgraph_msgs/msg/Clock",
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::cdr;

    #[test]
    fn marker_array_round_trips_through_cdr() {
        let m = MarkerArray {
            markers: vec![Marker {
                ns: "owas".into(),
                id: 3,
                type_: Marker::TEXT_VIEW_FACING,
                text: "cut 0.12".into(),
                points: vec![Point {
                    x: 1.0,
                    y: 2.0,
                    z: 3.0,
                }],
                mesh_file: MeshFile {
                    filename: "x".into(),
                    data: vec![1, 2, 3],
                },
                ..Default::default()
            }],
        };
        let bytes = cdr::encode(&m).unwrap();
        assert_eq!(&bytes[..4], &[0, 1, 0, 0]);
        let back: MarkerArray = cdr::decode(&bytes).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn diagnostic_status_level_is_one_byte() {
        // An empty status: level (1 byte) then four empty strings/sequences, each a 4-byte
        // length aligned to 4, so the level must be followed by 3 bytes of padding.
        let s = DiagnosticStatus {
            level: DiagnosticStatus::WARN,
            ..Default::default()
        };
        let bytes = cdr::encode(&s).unwrap();
        // header 4 + level 1 + pad 3 + name (4 + 1 NUL) + pad 3 + message 5 + pad 3 +
        // hardware_id 5 + pad 3 + values length 4.
        assert_eq!(bytes[4], 1);
        assert_eq!(bytes.len(), 4 + 4 + 8 + 8 + 8 + 4);
    }

    #[test]
    fn schemas_list_each_dependency_once() {
        let s = schema_text("visualization_msgs/msg/MarkerArray").unwrap();
        for dep in [
            "visualization_msgs/msg/Marker",
            "std_msgs/msg/Header",
            "builtin_interfaces/msg/Time",
            "geometry_msgs/msg/Pose",
            "geometry_msgs/msg/Point",
            "geometry_msgs/msg/Quaternion",
            "sensor_msgs/msg/CompressedImage",
            "visualization_msgs/msg/MeshFile",
            "builtin_interfaces/msg/Duration",
        ] {
            assert_eq!(
                s.matches(&format!("MSG: {dep}\n")).count(),
                1,
                "{dep} in\n{s}"
            );
        }
        let d = <DiagnosticArray as RosMessage>::schema_text();
        assert!(d.contains("MSG: diagnostic_msgs/msg/KeyValue\n"));
        assert!(d.starts_with("std_msgs/Header header\n"));
    }
}
