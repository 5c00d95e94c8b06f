//! Takes longer than one temporal solve (`Pipeline::solve_take_clip`): the
//! trajectory refinement runs over overlapping windows and each frame comes from
//! the window that keeps it, exactly as that window solved alone answers it.

mod common;

use common::ring_cameras;
use serde_json::json;
use upose3d::camera::CameraSpec;
use upose3d::pipeline::{
    take_windows, validate, Clip, Models, Pipeline, PipelineError, TAKE_WINDOW_FRAMES,
};
use upose3d::schema::{NumberOrAuto, TriangulateOptions, TriangulateRequest};

const FRAMES: usize = 100;
const JOINTS: [&str; 2] = ["left_wrist", "right_ankle"];

/// Two joints moving at constant velocity (mm), frame by frame.
fn truth(frame: usize) -> [[f64; 3]; 2] {
    let t = frame as f64;
    [
        [100.0 + 4.0 * t, -200.0 + 1.5 * t, 50.0 - 2.0 * t],
        [-300.0 - 3.0 * t, 600.0 - 0.5 * t, -100.0 + 1.0 * t],
    ]
}

fn clip(amplitude: f64) -> (Vec<CameraSpec>, TriangulateRequest) {
    let cameras = ring_cameras(4);
    let frames = common::jittered_frames(&cameras, FRAMES, amplitude, |f| truth(f).to_vec());
    let request: TriangulateRequest = serde_json::from_value(json!({
        "cameras": cameras, "joints": JOINTS, "frames": frames,
        "options": {"method": "mle", "acceleration_sd": "auto"}
    }))
    .unwrap();
    let specs = serde_json::from_value(json!(cameras)).unwrap();
    (specs, request)
}

fn validated(amplitude: f64) -> (Clip, TriangulateOptions) {
    let (specs, request) = clip(amplitude);
    (validate(specs, &request).unwrap(), request.options)
}

fn point(frames: &[upose3d::schema::FrameOutput], f: usize, j: usize) -> [f64; 3] {
    frames[f].keypoints3d[j].unwrap_or_else(|| panic!("frame {f} joint {j} answered"))
}

#[tokio::test]
async fn a_long_take_is_solved_in_windows_that_one_solve_refuses() {
    let pipeline = Pipeline::with_models(Models::default());
    let (clip, options) = validated(0.0);
    assert!(clip.frames.len() > TAKE_WINDOW_FRAMES);
    let refused = pipeline.solve_clip(clip.clone(), &options).await.err();
    assert!(
        matches!(&refused, Some(PipelineError::Invalid { field, .. }) if field == "options.acceleration_sd"),
        "one solve refuses {FRAMES} frames"
    );
    let (_, solved) = pipeline.solve_take_clip(clip, &options).await.unwrap();
    assert_eq!(solved.frames.len(), FRAMES);
    for f in 0..FRAMES {
        for (j, expected) in truth(f).iter().enumerate() {
            let got = point(&solved.frames, f, j);
            let error = (0..3)
                .map(|a| (got[a] - expected[a]).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(error < 1e-3, "frame {f} joint {j}: {error} mm");
        }
    }
    assert!(
        solved.temporal_prior.is_some(),
        "the windows' prior is reported"
    );
}

#[tokio::test]
async fn each_frame_is_the_answer_of_the_window_that_keeps_it() {
    let pipeline = Pipeline::with_models(Models::default());
    let (clip, options) = validated(2.0);
    let (_, stitched) = pipeline
        .solve_take_clip(clip.clone(), &options)
        .await
        .unwrap();
    let windows = take_windows(FRAMES);
    assert!(windows.len() >= 3);
    for window in windows {
        let part = Clip {
            frames: clip.frames[window.start..window.end].to_vec(),
            ..clip.clone()
        };
        let (_, alone) = pipeline.solve_clip(part, &options).await.unwrap();
        for f in window.kept.0..window.kept.1 {
            for j in 0..JOINTS.len() {
                assert_eq!(
                    point(&stitched.frames, f, j),
                    point(&alone.frames, f - window.start, j),
                    "frame {f} joint {j} from {window:?}"
                );
            }
        }
    }
    // A short take, or one without a temporal prior, is one ordinary solve.
    let per_frame = TriangulateOptions {
        acceleration_sd: None,
        ..options.clone()
    };
    let (_, long) = pipeline
        .solve_take_clip(clip.clone(), &per_frame)
        .await
        .unwrap();
    let (_, once) = pipeline.solve_clip(clip, &per_frame).await.unwrap();
    assert_eq!(long.frames.len(), FRAMES);
    for f in 0..FRAMES {
        assert_eq!(point(&long.frames, f, 0), point(&once.frames, f, 0));
    }
    assert!(matches!(options.acceleration_sd, Some(NumberOrAuto::Auto)));
}
