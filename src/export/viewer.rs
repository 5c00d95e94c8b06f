//! The result viewer: one self-contained HTML page (`viewer.html`, plain
//! canvas drawing, no third-party code, no network) with the result embedded
//! as JSON. It plays the take: each person's 3D skeleton and 95 % ellipsoids,
//! the cameras as frusta, a timeline, and per camera the 2D keypoints over the
//! frame (and the image, where the data carries one).

use serde::Serialize;

use super::{Keypoints2dByFrame, Track};
use crate::camera::Camera;

/// The page; `UPOSE3D_DATA` marks where the result goes.
const TEMPLATE: &str = include_str!("viewer.html");
const DATA_MARK: &str = "/*UPOSE3D_DATA*/null";
/// Where the bone names go (the page's own reading of a result file).
const BONES_MARK: &str = "/*UPOSE3D_BONES*/[]";

/// Bones drawn between keypoints of these names, where the result has both.
const BONE_NAMES: [(&str, &str); 28] = [
    ("left_shoulder", "right_shoulder"),
    ("left_hip", "right_hip"),
    ("left_shoulder", "left_hip"),
    ("right_shoulder", "right_hip"),
    ("left_shoulder", "left_elbow"),
    ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"),
    ("right_elbow", "right_wrist"),
    ("left_hip", "left_knee"),
    ("left_knee", "left_ankle"),
    ("right_hip", "right_knee"),
    ("right_knee", "right_ankle"),
    ("nose", "left_eye"),
    ("nose", "right_eye"),
    ("left_eye", "left_ear"),
    ("right_eye", "right_ear"),
    ("left_ankle", "left_heel"),
    ("left_heel", "left_foot_index"),
    ("left_ankle", "left_foot_index"),
    ("right_ankle", "right_heel"),
    ("right_heel", "right_foot_index"),
    ("right_ankle", "right_foot_index"),
    ("left_wrist", "left_index"),
    ("left_wrist", "left_pinky"),
    ("left_wrist", "left_thumb"),
    ("right_wrist", "right_index"),
    ("right_wrist", "right_pinky"),
    ("right_wrist", "right_thumb"),
];

/// One camera as the page draws it (pinhole: lens distortion is not drawn).
#[derive(Debug, Clone, Serialize)]
pub struct ViewerCamera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    #[serde(rename = "K")]
    pub intrinsics: [[f64; 3]; 3],
    /// Camera from world rotation and translation.
    #[serde(rename = "R")]
    pub rotation: [[f64; 3]; 3],
    #[serde(rename = "t")]
    pub translation: [f64; 3],
}

impl ViewerCamera {
    pub fn from_camera(camera: &Camera) -> Self {
        let r = camera.rotation_camera_from_world();
        let t = camera.translation_camera_from_world();
        let k = camera.intrinsic_matrix();
        ViewerCamera {
            name: camera.name().to_string(),
            width: camera.width(),
            height: camera.height(),
            intrinsics: std::array::from_fn(|i| std::array::from_fn(|j| k[(i, j)])),
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
            translation: [t.x, t.y, t.z],
        }
    }
}

/// One frame of one person.
#[derive(Debug, Clone, Serialize)]
pub struct ViewerFrame {
    pub keypoints3d: Vec<Option<[f32; 3]>>,
    pub covariance: Vec<Option<[f32; 6]>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ViewerPerson {
    pub name: String,
    pub frames: Vec<ViewerFrame>,
    /// The fitted skeleton's keypoints per frame, if it was fitted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fitted: Option<Vec<Vec<Option<[f32; 3]>>>>,
}

/// Everything the page shows.
#[derive(Debug, Clone, Serialize)]
pub struct ViewerData {
    pub name: String,
    pub units: String,
    pub frame_rate: f64,
    pub joints: Vec<String>,
    /// Index pairs into `joints`.
    pub bones: Vec<[usize; 2]>,
    pub people: Vec<ViewerPerson>,
    pub cameras: Vec<ViewerCamera>,
    /// Per frame and camera, the 2D keypoints, raw pixels.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub keypoints2d: Option<Keypoints2dByFrame>,
    /// Per camera name, per frame: a `data:` image URL of the frame, or null.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub images: Option<std::collections::BTreeMap<String, Vec<Option<String>>>>,
}

/// The bones among these joints.
pub fn bones_between(joints: &[String]) -> Vec<[usize; 2]> {
    let index = |name: &str| joints.iter().position(|j| j == name);
    BONE_NAMES
        .iter()
        .filter_map(|(a, b)| Some([index(a)?, index(b)?]))
        .collect()
}

fn f32s<const N: usize>(v: &[f64; N]) -> [f32; N] {
    std::array::from_fn(|i| v[i] as f32)
}

impl ViewerData {
    /// One person's track (and its fitted keypoints) with the rig's cameras.
    pub fn single_person(
        name: &str,
        track: &Track,
        cameras: &[Camera],
        fitted: Option<&[Vec<Option<[f64; 3]>>]>,
    ) -> Self {
        let frames = track
            .frames
            .iter()
            .map(|f| ViewerFrame {
                keypoints3d: f.keypoints3d.iter().map(|p| p.as_ref().map(f32s)).collect(),
                covariance: f.covariance.iter().map(|c| c.as_ref().map(f32s)).collect(),
            })
            .collect();
        let fitted = fitted.map(|frames| {
            frames
                .iter()
                .map(|f| f.iter().map(|p| p.as_ref().map(f32s)).collect())
                .collect()
        });
        ViewerData {
            name: name.to_string(),
            units: track.units.to_string(),
            frame_rate: track.frame_rate,
            joints: track.joints.to_vec(),
            bones: bones_between(track.joints),
            people: vec![ViewerPerson {
                name: "person 1".into(),
                frames,
                fitted,
            }],
            cameras: cameras.iter().map(ViewerCamera::from_camera).collect(),
            keypoints2d: None,
            images: None,
        }
    }
}

/// The page with `data` embedded, or the empty page that opens a result file.
pub fn viewer_page(data: Option<&ViewerData>) -> Result<String, serde_json::Error> {
    let json = match data {
        // `</` cannot end the script element early once escaped.
        Some(d) => serde_json::to_string(d)?.replace("</", "<\\/"),
        None => "null".to_string(),
    };
    let bones = serde_json::to_string(&BONE_NAMES)?;
    // The bones first: the result's own text may hold anything.
    Ok(TEMPLATE
        .replacen(BONES_MARK, &bones, 1)
        .replacen(DATA_MARK, &json, 1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::tests::frame;

    #[test]
    fn the_page_embeds_the_result_once_and_escapes_script_ends() {
        let joints = vec![
            "left_hip".to_string(),
            "</script>".to_string(),
            "left_knee".into(),
        ];
        let frames = vec![frame(vec![
            Some([1.0, 2.0, 3.0]),
            None,
            Some([1.0, 2.0, 2.5]),
        ])];
        let track = Track::new(&joints, "m", 30.0, &frames);
        let data = ViewerData::single_person("take", &track, &[], None);
        assert_eq!(data.bones, vec![[0, 2]]);
        let page = viewer_page(Some(&data)).expect("page");
        assert!(!page.contains(DATA_MARK));
        assert_eq!(
            page.matches("</script>").count(),
            TEMPLATE.matches("</script>").count()
        );
        assert!(page.contains("\"frame_rate\":30.0"));
        let empty = viewer_page(None).expect("empty");
        assert!(empty.contains(">null</script>"));
    }
}
