//! Sessions (`upose3d::session`): frames appended a few at a time are answered
//! once each, in order, `lag` frames late; per-frame methods answer exactly what
//! one request with every frame answers; a fixed-lag temporal session stays close
//! to the offline solve of the whole take; bad appends change nothing; the
//! buffer stays bounded however long the session runs.

mod common;

use common::ring_cameras;
use serde_json::{json, Value};
use upose3d::camera::CameraSpec;
use upose3d::pipeline::{take_windows, validate, Models, Pipeline};
use upose3d::schema::{FrameInput, FrameOutput, SessionOptions, TriangulateRequest};
use upose3d::session::{AppendAt, Session, SessionError, SessionSpec};

const JOINTS: [&str; 2] = ["left_wrist", "right_ankle"];

/// Two joints on smooth curves (mm).
fn truth(frame: usize) -> [[f64; 3]; 2] {
    let t = frame as f64 / 10.0;
    [
        [300.0 * t.sin(), -200.0 + 80.0 * t.cos(), 50.0 - 20.0 * t],
        [-300.0 + 40.0 * t, 600.0 - 150.0 * (0.7 * t).sin(), -100.0],
    ]
}

fn frames(count: usize, amplitude: f64) -> Vec<Value> {
    common::jittered_frames(&ring_cameras(4), count, amplitude, |f| truth(f).to_vec())
}

fn specs() -> Vec<CameraSpec> {
    serde_json::from_value(json!(ring_cameras(4))).unwrap()
}

fn session(options: Value) -> Session {
    let options: SessionOptions = serde_json::from_value(options).unwrap();
    let spec = SessionSpec {
        rig: None,
        cameras: specs(),
        joints: Some(JOINTS.iter().map(|j| j.to_string()).collect()),
        options,
    };
    Session::new("test".into(), spec, None).unwrap()
}

fn typed(frames: &[Value]) -> Vec<FrameInput> {
    serde_json::from_value(json!(frames)).unwrap()
}

/// The whole clip as one `/v1/triangulate`-style solve (`upose3d run` for a take).
async fn offline(pipeline: &Pipeline, frames: &[Value], options: Value) -> Vec<FrameOutput> {
    let request: TriangulateRequest = serde_json::from_value(json!({
        "cameras": ring_cameras(4), "joints": JOINTS, "frames": frames, "options": options
    }))
    .unwrap();
    let clip = validate(specs(), &request).unwrap();
    let (_, solved) = pipeline
        .solve_take_clip(clip, &request.options)
        .await
        .unwrap();
    solved.frames
}

/// Feeds `frames` `step` at a time and flushes; every answered frame with its index.
async fn feed(
    pipeline: &Pipeline,
    session: &mut Session,
    frames: &[Value],
    step: usize,
) -> Vec<(u64, FrameOutput)> {
    let mut answered = Vec::new();
    for (i, chunk) in frames.chunks(step).enumerate() {
        let at = AppendAt {
            first_index: Some((i * step) as u64),
            flush: false,
        };
        let answer = session
            .append_keypoints(pipeline, typed(chunk), at)
            .await
            .unwrap();
        answered.extend(answer.frames.into_iter().map(|f| (f.index, f.frame)));
    }
    let last = AppendAt {
        first_index: None,
        flush: true,
    };
    let answer = session
        .append_keypoints(pipeline, Vec::new(), last)
        .await
        .unwrap();
    answered.extend(answer.frames.into_iter().map(|f| (f.index, f.frame)));
    answered
}

/// Appends one frame, at whatever index is next.
async fn append_one(
    pipeline: &Pipeline,
    session: &mut Session,
    frame: &Value,
) -> upose3d::session::Answer {
    session
        .append_keypoints(
            pipeline,
            typed(std::slice::from_ref(frame)),
            AppendAt::default(),
        )
        .await
        .unwrap()
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

#[tokio::test]
async fn a_per_frame_session_answers_what_one_request_answers() {
    let pipeline = Pipeline::with_models(Models::default());
    let clip = frames(30, 1.5);
    let whole = offline(&pipeline, &clip, json!({"method": "mle"})).await;
    for (lag, step) in [(0, 1), (3, 1), (2, 7)] {
        let mut live = session(json!({"method": "mle", "lag": lag}));
        let answered = feed(&pipeline, &mut live, &clip, step).await;
        let indices: Vec<u64> = answered.iter().map(|(i, _)| *i).collect();
        assert_eq!(
            indices,
            (0..30).collect::<Vec<u64>>(),
            "lag {lag} step {step}"
        );
        for (index, frame) in &answered {
            assert_eq!(
                frame.keypoints3d, whole[*index as usize].keypoints3d,
                "frame {index}"
            );
            assert_eq!(frame.covariance, whole[*index as usize].covariance);
        }
    }
}

#[tokio::test]
async fn a_lag_delays_each_frame_by_exactly_lag_frames() {
    let pipeline = Pipeline::with_models(Models::default());
    let clip = frames(12, 1.0);
    let mut live = session(json!({"method": "mle", "lag": 4}));
    for (f, frame) in clip.iter().enumerate() {
        let answer = append_one(&pipeline, &mut live, frame).await;
        let indices: Vec<u64> = answer.frames.iter().map(|f| f.index).collect();
        match f.checked_sub(4) {
            Some(final_frame) => assert_eq!(indices, vec![final_frame as u64], "after {f}"),
            None => assert!(indices.is_empty(), "after {f}: {indices:?}"),
        }
        assert_eq!(live.info(0.0).pending, (f + 1).min(4));
    }
}

/// The fixed-lag smoother: with 24 frames of future and of past, each frame's
/// trajectory solve is the offline one (`upose3d run`: windows of 48 frames)
/// to half a millimetre, except near the offline windows' seams, where the
/// offline solve sees only 8 frames on one side and the session 24 — there the
/// session is the closer of the two to the truth. Causal (lag 0) it is further
/// off; the figures are printed.
#[tokio::test]
async fn a_fixed_lag_temporal_session_follows_the_offline_solve() {
    let pipeline = Pipeline::with_models(Models::default());
    let clip = frames(120, 2.0);
    let whole = offline(
        &pipeline,
        &clip,
        json!({"method": "mle", "acceleration_sd": 2.0}),
    )
    .await;
    let seams: Vec<u64> = take_windows(clip.len())
        .iter()
        .skip(1)
        .map(|w| w.kept.0 as u64)
        .collect();
    let near_seam = |index: u64| seams.iter().any(|&s| index + 4 >= s && index < s + 4);
    let truth_error = |frame: &FrameOutput, index: usize| {
        (0..JOINTS.len())
            .map(|j| distance(frame.keypoints3d[j].unwrap(), truth(index)[j]))
            .sum::<f64>()
            / JOINTS.len() as f64
    };
    let offline_error = whole
        .iter()
        .enumerate()
        .map(|(i, f)| truth_error(f, i))
        .sum::<f64>()
        / whole.len() as f64;
    for lag in [0, 24] {
        let mut live = session(json!({
            "method": "mle", "acceleration_sd": 2.0, "lag": lag, "history": 24
        }));
        let answered = feed(&pipeline, &mut live, &clip, 1).await;
        assert_eq!(answered.len(), clip.len());
        let apart = |index: u64, frame: &FrameOutput| {
            (0..JOINTS.len())
                .map(|j| {
                    distance(
                        frame.keypoints3d[j].unwrap(),
                        whole[index as usize].keypoints3d[j].unwrap(),
                    )
                })
                .fold(0.0_f64, f64::max)
        };
        let away = answered
            .iter()
            .filter(|(i, _)| !near_seam(*i))
            .map(|(i, f)| apart(*i, f))
            .fold(0.0_f64, f64::max);
        let anywhere = answered
            .iter()
            .map(|(i, f)| apart(*i, f))
            .fold(0.0_f64, f64::max);
        let live_error = answered
            .iter()
            .map(|(i, f)| truth_error(f, *i as usize))
            .sum::<f64>()
            / answered.len() as f64;
        eprintln!(
            "lag {lag}: to the offline solve {away:.3} mm away from its seams, {anywhere:.3} anywhere; \
             to the truth {live_error:.3} mm (offline {offline_error:.3})"
        );
        if lag == 24 {
            assert!(away < 0.5, "lag 24: {away} mm from the offline solve");
            assert!(
                live_error <= offline_error,
                "{live_error} vs {offline_error}"
            );
        } else {
            assert!(away > 0.5, "causal answers differ from the smoother's");
        }
    }
}

#[tokio::test]
async fn repeated_skipped_or_invalid_frames_change_nothing() {
    let pipeline = Pipeline::with_models(Models::default());
    let clip = frames(6, 1.0);
    let mut live = session(json!({"method": "mle"}));
    let at = |first: u64| AppendAt {
        first_index: Some(first),
        flush: false,
    };
    live.append_keypoints(&pipeline, typed(&clip[..3]), at(0))
        .await
        .unwrap();
    let repeated = live
        .append_keypoints(&pipeline, typed(&clip[2..4]), at(2))
        .await;
    assert!(
        matches!(
            repeated,
            Err(SessionError::Repeated {
                first: 2,
                end: 3,
                expected: 3
            })
        ),
        "{:?}",
        repeated.err()
    );
    let skipped = live
        .append_keypoints(&pipeline, typed(&clip[4..]), at(4))
        .await;
    assert!(matches!(
        skipped,
        Err(SessionError::Skipped {
            first: 4,
            expected: 3
        })
    ));
    let mut bad = typed(&clip[3..4]);
    bad[0].views[1].camera = "no_such_camera".into();
    let invalid = live.append_keypoints(&pipeline, bad, at(3)).await;
    assert!(
        matches!(invalid, Err(SessionError::Pipeline(_))),
        "{:?}",
        invalid.err()
    );
    assert_eq!(
        live.info(0.0).next_index,
        3,
        "nothing of the failed appends was kept"
    );
    let answer = live
        .append_keypoints(&pipeline, typed(&clip[3..]), at(3))
        .await
        .unwrap();
    let indices: Vec<u64> = answer.frames.iter().map(|f| f.index).collect();
    assert_eq!(indices, vec![3, 4, 5]);
}

/// A session that runs for a long time holds no more than its history, its lag
/// and one append: the memory of a long capture is constant.
#[tokio::test]
async fn a_long_session_holds_a_bounded_buffer() {
    let pipeline = Pipeline::with_models(Models::default());
    let clip = frames(50, 1.0);
    let mut live = session(json!({"method": "dlt", "lag": 5, "history": 10}));
    let mut answered = 0;
    for round in 0..40 {
        for (f, frame) in clip.iter().enumerate() {
            let answer = append_one(&pipeline, &mut live, frame).await;
            answered += answer.frames.len();
            let info = live.info(0.0);
            assert!(
                info.buffered <= 10 + 5 + 1,
                "round {round} frame {f}: {info:?}"
            );
        }
    }
    assert_eq!(answered, 40 * 50 - 5);
    assert_eq!(live.info(0.0).next_index, 2000);
}

#[test]
fn options_beyond_the_limits_are_refused_with_their_field() {
    let spec = |options: Value| SessionSpec {
        rig: None,
        cameras: specs(),
        joints: None,
        options: serde_json::from_value(options).unwrap(),
    };
    for (options, field) in [
        (json!({"lag": 1000}), "options.lag"),
        (json!({"history": 1000}), "options.history"),
    ] {
        match Session::new("x".into(), spec(options.clone()), None) {
            Err(SessionError::Invalid { field: got, .. }) => assert_eq!(got, field),
            other => panic!("{options}: {:?}", other.err()),
        }
    }
    match Session::new("x".into(), spec(json!({"lagg": 3, "method": "mle"})), None) {
        Err(SessionError::Invalid { field, message }) => {
            assert_eq!(field, "options");
            assert!(message.contains("`lagg`"), "{message}");
        }
        other => panic!("unknown option names are refused: {:?}", other.err()),
    }
}
