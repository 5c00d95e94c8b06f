//! Several people through `/v1/triangulate` (views with `persons`): the persons
//! of every view associated across views and tracked with stable ids, each
//! solved like a single person; bad multi-person input answered 4xx with the
//! field to blame, or with a documented `unmatched` entry, never a 5xx.

mod common;

use common::{coco_pose, post_json, ring_cameras, views_of, Server, COCO_17};
use serde_json::{json, Value};

/// The COCO body moved `dx` mm along the world x axis.
fn body_at(dx: f64, variant: usize) -> Vec<[f64; 3]> {
    coco_pose(variant)
        .into_iter()
        .map(|[x, y, z]| [x + dx, y, z])
        .collect()
}

/// Where person `a` (variant 0) and `b` (variant 1) stand in a frame: walking
/// towards each other, 30 mm per frame each.
fn centres(frame: usize) -> (f64, f64) {
    let step = 30.0 * frame as f64;
    (-700.0 + step, 700.0 - step)
}

/// Per camera, the `persons` of two bodies (in an order that differs per view).
fn two_person_views(cameras: &[Value], frame: usize) -> Vec<Value> {
    let (xa, xb) = centres(frame);
    let a = views_of(cameras, &body_at(xa, 0));
    let b = views_of(cameras, &body_at(xb, 1));
    a.iter()
        .zip(&b)
        .enumerate()
        .map(|(v, (a, b))| {
            let (first, second) = if v % 2 == 0 { (a, b) } else { (b, a) };
            json!({"camera": a["camera"], "persons": [
                {"keypoints": first["keypoints"]},
                {"keypoints": second["keypoints"]},
            ]})
        })
        .collect()
}

fn request(cameras: &[Value], frames: Vec<Value>) -> Value {
    json!({"cameras": cameras, "joints": COCO_17, "frames": frames, "options": {"method": "mle"}})
}

fn field(body: &Value) -> &str {
    body["error"]["field"].as_str().unwrap_or_default()
}

#[tokio::test]
async fn two_people_get_two_stable_ids_and_their_own_3d() {
    let server = Server::start();
    let cameras = ring_cameras(4);
    let frames: Vec<Value> = (0..4)
        .map(|f| json!({"views": two_person_views(&cameras, f)}))
        .collect();
    let (status, body) = post_json(&server, "/v1/triangulate", &request(&cameras, frames)).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["tracks"].as_array().unwrap().len(), 2, "{body}");
    // Persons sent without sigma or scores: each track's covariances carry the
    // default placement sd (30 mm).
    for track in body["tracks"].as_array().unwrap() {
        assert_eq!(track["placement_sd"], json!(30.0), "{track}");
    }
    for (f, frame) in body["frames"].as_array().unwrap().iter().enumerate() {
        let persons = frame["persons"].as_array().unwrap();
        assert_eq!(persons.len(), 2, "frame {f}: {frame}");
        assert!(frame.get("unmatched").is_none(), "frame {f}: {frame}");
        for person in persons {
            let id = person["id"].as_u64().unwrap();
            // Each keeps its side of the rig (they are 1.16 m apart at the end).
            let x = person["keypoints3d"][5][0].as_f64().unwrap();
            let (xa, xb) = centres(f);
            let left = x < 0.5 * (xa + xb);
            let truth = if left { body_at(xa, 0) } else { body_at(xb, 1) };
            for (j, point) in person["keypoints3d"].as_array().unwrap().iter().enumerate() {
                let p: Vec<f64> = point
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                let error = (0..3)
                    .map(|i| (p[i] - truth[j][i]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                assert!(error < 1.0, "frame {f} person {id} joint {j}: {error} mm");
            }
            assert_eq!(person["views_2d"].as_object().unwrap().len(), 4);
            let expected_id = body["frames"][0]["persons"]
                .as_array()
                .unwrap()
                .iter()
                .find(|p| (p["keypoints3d"][5][0].as_f64().unwrap() < 0.0) == left)
                .map(|p| p["id"].as_u64().unwrap());
            assert_eq!(
                Some(id),
                expected_id,
                "frame {f}: the id stays with its person"
            );
        }
    }
}

#[tokio::test]
async fn bad_multi_person_input_is_refused_or_listed_as_unmatched() {
    let server = Server::start();
    let cameras = ring_cameras(4);
    let post = |frames: Vec<Value>| {
        let body = request(&cameras, frames);
        let server = &server;
        async move { post_json(server, "/v1/triangulate", &body).await }
    };

    // `keypoints` and `persons` in one view.
    let mut views = two_person_views(&cameras, 0);
    views[0]["keypoints"] = views[0]["persons"][0]["keypoints"].clone();
    let (status, body) = post(vec![json!({"views": views})]).await;
    assert_eq!(
        (status, field(&body)),
        (422, "frames[0].views[0].persons"),
        "{body}"
    );

    // More persons in a view than the limit.
    let mut views = two_person_views(&cameras, 0);
    let one = views[1]["persons"][0].clone();
    views[1]["persons"] = Value::Array(vec![one; 17]);
    let (status, body) = post(vec![json!({"views": views})]).await;
    assert_eq!(
        (status, field(&body)),
        (413, "frames[0].views[1].persons"),
        "{body}"
    );

    // More association work than one request may ask: 16 persons in each of 4
    // views make 1,536 pairs a frame, 326 frames more than 500,000.
    let mut views = two_person_views(&cameras, 0);
    for view in views.iter_mut() {
        let one = view["persons"][0].clone();
        view["persons"] = Value::Array(vec![one; 16]);
    }
    let (status, body) = post(vec![json!({"views": views}); 326]).await;
    assert_eq!(status, 413, "{body}");
    assert!(
        body["error"]["message"].as_str().unwrap().contains("pairs"),
        "{body}"
    );

    // View-level sigma beside `persons`.
    let mut views = two_person_views(&cameras, 0);
    views[2]["sigma"] = json!(vec![[2.0, 2.0]; 17]);
    let (status, body) = post(vec![json!({"views": views})]).await;
    assert_eq!(
        (status, field(&body)),
        (422, "frames[0].views[2].sigma"),
        "{body}"
    );

    // A person whose keypoint list is too short.
    let mut views = two_person_views(&cameras, 0);
    views[3]["persons"][1]["keypoints"] = json!([[1.0, 2.0]]);
    let (status, body) = post(vec![json!({"views": views})]).await;
    assert_eq!(
        (status, field(&body)),
        (422, "frames[0].views[3].persons[1].keypoints"),
        "{body}"
    );

    // A person with no valid keypoint, and the same person listed twice: both
    // answered, both listed as unmatched with the reason.
    let mut views = two_person_views(&cameras, 0);
    let persons = views[1]["persons"].as_array_mut().unwrap();
    persons.push(json!({"keypoints": vec![Value::Null; 17]}));
    let copy = persons[0].clone();
    persons.push(copy);
    let (status, body) = post(vec![json!({"views": views})]).await;
    assert_eq!(status, 200, "{body}");
    let frame = &body["frames"][0];
    assert_eq!(frame["persons"].as_array().unwrap().len(), 2, "{frame}");
    let unmatched = frame["unmatched"].as_array().unwrap();
    assert_eq!(unmatched.len(), 2, "{frame}");
    assert_eq!(
        unmatched[0],
        json!({"camera": "cam01", "person": 2, "reason": "too_few_keypoints"})
    );
    assert_eq!(
        unmatched[1],
        json!({"camera": "cam01", "person": 3, "reason": "duplicate", "duplicate_of": 0})
    );
    for person in frame["persons"].as_array().unwrap() {
        let taken = person["views_2d"]["cam01"].as_u64().unwrap();
        assert!(taken < 2, "{person}");
    }

    // A frame where nobody is seen twice: an empty frame, not an error.
    let views: Vec<Value> = cameras
        .iter()
        .map(|c| json!({"camera": c["name"], "persons": []}))
        .collect();
    let (status, body) = post(vec![json!({"views": views})]).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["frames"][0]["persons"], json!([]));
    assert_eq!(body["tracks"], json!([]));
}

/// The committed three-actor clip (toolkit corruption, person-person occlusion,
/// a bystander in one view, persons shuffled per view; tests/fixtures/multiperson)
/// through the server: every actor found in nearly every frame it is listed in
/// two views, no id switch, nothing built from the bystander.
#[tokio::test]
async fn three_actors_with_a_bystander_are_found_and_keep_their_ids() {
    use upose3d::eval::persons::{score_clip, PersonsSet};
    use upose3d::schema::{PersonsFrameOutput, TriangulateOptions};

    let path = common::repo_root().join("tests/fixtures/multiperson/three_actors.json");
    let set = PersonsSet::read(&path).expect("fixture");
    let clip = &set.clips[0];
    let options = TriangulateOptions {
        method: upose3d::schema::Method::Mle,
        ..Default::default()
    };
    let body = serde_json::to_value(clip.request(&set.joints, &options)).unwrap();
    let server = Server::start();
    let (status, response) = post_json(&server, "/v1/triangulate", &body).await;
    assert_eq!(status, 200, "{response}");
    let frames: Vec<PersonsFrameOutput> =
        serde_json::from_value(response["frames"].clone()).expect("frames");
    assert_eq!(frames.len(), clip.frames.len());
    let score = score_clip(clip, &frames, None);
    assert!(score.actor_frames >= 40, "{score:?}");
    assert!(
        score.found as f64 >= 0.97 * score.actor_frames as f64,
        "{score:?}"
    );
    assert_eq!(score.id_switches, 0, "{score:?}");
    assert_eq!(score.with_bystander, 0, "{score:?}");
    assert_eq!(score.mixed, 0, "{score:?}");
    // The bystander is listed as unmatched wherever it is listed.
    let mut bystanders = 0;
    for (f, frame) in frames.iter().enumerate() {
        for (v, owners) in clip.owners[f].iter().enumerate() {
            let camera = &clip.frames[f].views[v].camera;
            for (p, _) in owners.iter().enumerate().filter(|(_, &o)| o < 0) {
                bystanders += 1;
                assert!(
                    frame
                        .unmatched
                        .iter()
                        .any(|u| &u.camera == camera && u.person == p),
                    "frame {f}: the bystander of {camera} is not unmatched"
                );
            }
        }
    }
    assert!(bystanders >= clip.frames.len() - 1);
    // One track per actor.
    assert_eq!(
        response["tracks"].as_array().unwrap().len(),
        clip.actors,
        "{}",
        response["tracks"]
    );
}
