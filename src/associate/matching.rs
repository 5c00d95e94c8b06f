//! Association of one frame: which 2D persons of different views are the same
//! person. Every pair of persons in two views seeds a hypothesis when their
//! keypoints triangulate consistently; a hypothesis grows by the person of each
//! further view that its 3D reprojects onto at its size; hypotheses are accepted
//! greedily, most views first and then least cost, and never take two persons of
//! one view or a person already taken. Errors are reprojection errors relative to the 2D
//! person's size, so one threshold holds near and far from the cameras.

use nalgebra::{Matrix3, SVector, Vector2, Vector3};

use crate::camera::Camera;
use crate::stats::median;

/// Person size (undistorted pixels, the diagonal of its keypoints' box) below
/// which errors are measured against this floor instead.
const MIN_PERSON_SIZE_PX: f64 = 16.0;
/// Determinant of the rays' normal matrix below which a joint's rays are parallel.
const MIN_RAY_NORMAL_DETERMINANT: f64 = 1e-9;
/// The quantile of a member's joint errors that is its cost: below the median,
/// so a third of its joints may be swapped, occluded or replaced by an
/// occluder's and it still counts as that person.
const MEMBER_QUANTILE: f64 = 0.35;
/// A member whose median joint error is beyond this times the threshold is not
/// that person, whatever its better joints say.
const MEDIAN_FACTOR: f64 = 1.5;
/// A group's joint is kept in its rough 3D when every member that saw it is
/// within this times the threshold.
const CONSISTENT_FACTOR: f64 = 2.0;
/// Loose first test on persons' keypoint means, relative to the person's size:
/// far beyond any one person's pose, well short of two people's distance.
const CENTROID_GATE: f64 = 0.35;
/// Relative error given to a joint that projects behind a camera.
const BEHIND_CAMERA_ERROR: f64 = 1.0;

/// Settings of the association.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AssociationParams {
    /// Largest median reprojection error of a member, relative to its size.
    pub max_relative_error: f64,
    /// Fewest joints two persons (or a person and a hypothesis) must share.
    pub min_common_joints: usize,
}

/// Default `max_relative_error`: a tenth of a person's size (about 20 px for a
/// person 200 px tall); persons side by side differ by more than that in at
/// least one view of a rig that surrounds them.
pub const DEFAULT_MAX_RELATIVE_ERROR: f64 = 0.1;
/// Default `min_common_joints`.
pub const DEFAULT_MIN_COMMON_JOINTS: usize = 3;

impl Default for AssociationParams {
    fn default() -> Self {
        AssociationParams {
            max_relative_error: DEFAULT_MAX_RELATIVE_ERROR,
            min_common_joints: DEFAULT_MIN_COMMON_JOINTS,
        }
    }
}

/// One 3D person of a frame (and, while the frame is associated, a hypothesis):
/// the 2D person it took in each view (or none) and a rough 3D per joint
/// (least-squares intersection of the members' rays).
#[derive(Clone, Debug, PartialEq)]
pub struct Group {
    /// Per view, the index of the 2D person taken.
    pub members: Vec<Option<usize>>,
    pub joints: Vec<Option<Vector3<f64>>>,
    /// Mean over the members of their median relative reprojection error.
    pub cost: f64,
}

impl Group {
    /// How many views the group took a person from.
    pub fn view_count(&self) -> usize {
        self.members.iter().flatten().count()
    }

    /// Whether `self` should be accepted before `other`: more views, then less cost.
    fn better_than(&self, other: &Group) -> bool {
        (self.view_count(), -self.cost) > (other.view_count(), -other.cost)
    }
}

/// Why a 2D person took part in no group.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unmatched {
    /// Fewer valid keypoints than `min_common_joints`.
    TooFewKeypoints,
    /// No person of another view is consistent with it.
    NoMatch,
}

/// The association of one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameAssociation {
    pub groups: Vec<Group>,
    /// `(view, person, why)` of every 2D person in no group.
    pub unmatched: Vec<(usize, usize, Unmatched)>,
}

/// A 2D person's keypoints in the forms the geometry needs.
struct Prepared {
    undistorted: Vec<Option<Vector2<f64>>>,
    /// Per joint, the ray's origin and unit direction in the world.
    rays: Vec<Option<(Vector3<f64>, Vector3<f64>)>>,
    size: f64,
    valid: usize,
    /// The mean of the keypoints (undistorted pixels) and the ray through it.
    centroid: Option<(Vector2<f64>, (Vector3<f64>, Vector3<f64>))>,
}

impl Prepared {
    fn new(camera: &Camera, keypoints: &[Option<[f64; 2]>]) -> Self {
        let mut undistorted = Vec::with_capacity(keypoints.len());
        let mut rays = Vec::with_capacity(keypoints.len());
        for keypoint in keypoints {
            let normalized = keypoint.and_then(|[u, v]| {
                camera
                    .normalized_from_raw_pixel(&Vector2::new(u, v))
                    .ok()
                    .filter(|n| n.iter().all(|x| x.is_finite()))
            });
            undistorted.push(normalized.map(|n| camera.intrinsics().pixel_from_normalized(&n)));
            rays.push(normalized.map(|n| {
                let ray = camera.ray_through_normalized(&n);
                (ray.origin_in_world, ray.direction_in_world)
            }));
        }
        let valid = undistorted.iter().flatten().count();
        let centroid = (valid > 0).then(|| {
            let mean = undistorted.iter().flatten().sum::<Vector2<f64>>() / valid as f64;
            let ray =
                camera.ray_through_normalized(&camera.intrinsics().normalized_from_pixel(&mean));
            (mean, (ray.origin_in_world, ray.direction_in_world))
        });
        Prepared {
            size: box_diagonal(&undistorted).max(MIN_PERSON_SIZE_PX),
            undistorted,
            rays,
            valid,
            centroid,
        }
    }
}

/// The diagonal of the box around the points (0 when there are none).
fn box_diagonal<const D: usize>(points: &[Option<SVector<f64, D>>]) -> f64 {
    let mut low = SVector::<f64, D>::repeat(f64::INFINITY);
    let mut high = SVector::<f64, D>::repeat(f64::NEG_INFINITY);
    for p in points.iter().flatten() {
        low = low.inf(p);
        high = high.sup(p);
    }
    let diagonal = (high - low).norm();
    if diagonal.is_finite() {
        diagonal
    } else {
        0.0
    }
}

/// A pair closer than this fraction of its size (median joint distance) to a
/// person found with more views is that person seen wrongly.
const DUPLICATE_FRACTION: f64 = 0.15;
/// A pair's member is a person found with more views, who has no one in the
/// member's view, when its cost against that person is within this times the
/// threshold: looser than the growth test (on the synthetic multi-person set,
/// such views of an occluded actor sit at 1.7–2.0 times it, other people's at 2.6
/// and beyond).
const UNSEEN_VIEW_FACTOR: f64 = 2.5;
/// Fraction of a pair's expected box in a further view that some person there
/// must cover for the pair to be believed (hidden behind, or seen wrongly).
const MIN_COVERED_FRACTION: f64 = 0.3;

/// An axis-aligned box in undistorted pixels.
struct PixelBox {
    low: Vector2<f64>,
    high: Vector2<f64>,
}

impl PixelBox {
    fn of(points: &[Option<Vector2<f64>>]) -> Option<Self> {
        let mut low = Vector2::repeat(f64::INFINITY);
        let mut high = Vector2::repeat(f64::NEG_INFINITY);
        for p in points.iter().flatten() {
            low = low.inf(p);
            high = high.sup(p);
        }
        (low.x <= high.x && low.y <= high.y).then_some(PixelBox { low, high })
    }

    /// The fraction of `self`'s area that `other` covers (1 for a point inside).
    fn covered_fraction(&self, other: &PixelBox) -> f64 {
        let low = self.low.sup(&other.low);
        let high = self.high.inf(&other.high);
        let side = (high - low).map(|x| x.max(0.0));
        let own = (self.high - self.low).map(|x| x.max(1.0));
        let overlap_inside = low.x <= high.x && low.y <= high.y;
        if !overlap_inside {
            return 0.0;
        }
        (side.x.max(1.0) * side.y.max(1.0)) / (own.x * own.y)
    }
}

/// The mean of the points there are.
fn mean_point(points: &[Option<Vector3<f64>>]) -> Option<Vector3<f64>> {
    let count = points.iter().flatten().count();
    (count > 0).then(|| points.iter().flatten().sum::<Vector3<f64>>() / count as f64)
}

/// Median distance between two persons' joints over the joints both have, if
/// they share at least `min_shared` (and one).
pub fn median_distance(
    a: &[Option<Vector3<f64>>],
    b: &[Option<Vector3<f64>>],
    min_shared: usize,
) -> Option<f64> {
    let mut distances: Vec<f64> = a
        .iter()
        .zip(b)
        .filter_map(|(p, q)| Some((p.as_ref()? - q.as_ref()?).norm()))
        .collect();
    if distances.len() < min_shared {
        return None;
    }
    median(&mut distances)
}

/// The point nearest (least squares) to the rays, if they are not parallel.
fn intersect_rays(rays: &[(Vector3<f64>, Vector3<f64>)]) -> Option<Vector3<f64>> {
    if rays.len() < 2 {
        return None;
    }
    // Σ (I − d dᵀ) x = Σ (I − d dᵀ) o, with unit directions d: the symmetric
    // normal matrix from its six entries, solved by its adjugate.
    let (mut xx, mut xy, mut xz, mut yy, mut yz, mut zz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let mut rhs = Vector3::zeros();
    for (origin, d) in rays {
        xx += 1.0 - d.x * d.x;
        yy += 1.0 - d.y * d.y;
        zz += 1.0 - d.z * d.z;
        xy -= d.x * d.y;
        xz -= d.x * d.z;
        yz -= d.y * d.z;
        rhs += origin - d * d.dot(origin);
    }
    let adjugate = Matrix3::new(
        yy * zz - yz * yz,
        xz * yz - xy * zz,
        xy * yz - xz * yy,
        xz * yz - xy * zz,
        xx * zz - xz * xz,
        xy * xz - xx * yz,
        xy * yz - xz * yy,
        xy * xz - xx * yz,
        xx * yy - xy * xy,
    );
    let determinant = xx * adjugate.m11 + xy * adjugate.m21 + xz * adjugate.m31;
    if determinant.abs() < MIN_RAY_NORMAL_DETERMINANT {
        return None;
    }
    let point = adjugate * rhs / determinant;
    let in_front = rays
        .iter()
        .all(|(origin, direction)| (point - origin).dot(direction) > 0.0);
    in_front.then_some(point)
}

/// Longest length (metres) a human bone can have in any 3D person, by canonical
/// joint names: generous (a tall adult's thigh is about 0.5 m, a detector's hip
/// sits a few cm off the joint), so only what no body does is refused. Two views
/// agree with almost any pair of 2D persons along their epipolar lines; a pair of
/// two different people (a bystander seen by one camera and someone else in
/// another) triangulates to a body metres wide, which this catches.
const BONE_LIMITS_M: [(&str, &str, f64); 10] = [
    ("left_shoulder", "left_elbow", 0.5),
    ("right_shoulder", "right_elbow", 0.5),
    ("left_elbow", "left_wrist", 0.45),
    ("right_elbow", "right_wrist", 0.45),
    ("left_hip", "left_knee", 0.65),
    ("right_hip", "right_knee", 0.65),
    ("left_knee", "left_ankle", 0.65),
    ("right_knee", "right_ankle", 0.65),
    ("left_shoulder", "right_shoulder", 0.6),
    ("left_hip", "right_hip", 0.5),
];

/// The first this many of [`BONE_LIMITS_M`] are limb bones, near joint first;
/// the rest are the shoulder and hip widths.
const LIMB_BONES: usize = 8;

/// Metres per rig unit, for the units a rig may state (`None`: unknown units).
pub fn metres_per_unit(units: &str) -> Option<f64> {
    match units.trim().to_ascii_lowercase().as_str() {
        "m" | "metre" | "metres" | "meter" | "meters" => Some(1.0),
        "cm" => Some(0.01),
        "mm" => Some(0.001),
        _ => None,
    }
}

/// The bones a 3D person is checked on, as joint indices with their longest
/// plausible length in rig units.
#[derive(Clone, Debug, PartialEq)]
pub struct BodyLimits {
    /// Near joint, far joint, longest length, whether a limb bone.
    bones: Vec<(usize, usize, f64, bool)>,
}

impl BodyLimits {
    /// The limits of [`BONE_LIMITS_M`] for the bones both of whose joints are in
    /// `joints`; `None` when the rig's units are unknown or no such bone exists.
    pub fn for_joints(joints: &[String], units: &str) -> Option<Self> {
        let scale = metres_per_unit(units)?;
        let index = |name: &str| joints.iter().position(|j| j == name);
        let bones: Vec<(usize, usize, f64, bool)> = BONE_LIMITS_M
            .iter()
            .enumerate()
            .filter_map(|(i, (a, b, metres))| {
                Some((index(a)?, index(b)?, metres / scale, i < LIMB_BONES))
            })
            .collect();
        (!bones.is_empty()).then_some(BodyLimits { bones })
    }

    /// The bones of `joints` (rig units) longer than their limits.
    fn too_long(&self, joints: &[Option<Vector3<f64>>]) -> Vec<(usize, usize, bool)> {
        let length = |a: usize, b: usize| {
            let (pa, pb) = (joints.get(a).copied()??, joints.get(b).copied()??);
            Some((pa - pb).norm())
        };
        self.bones
            .iter()
            .filter(|&&(a, b, longest, _)| length(a, b).is_some_and(|l| l > longest))
            .map(|&(a, b, _, limb)| (a, b, limb))
            .collect()
    }

    /// The joints of one solved person no body could have where they are: of
    /// each bone longer than its limit, the joint that another too-long bone also
    /// meets (an elbow both of whose bones are too long), else a limb's far end
    /// (the wrist of a too-long forearm: a limb bone is listed near end first).
    /// A too-long shoulder or hip width alone says nothing of which side is
    /// wrong and drops neither.
    pub fn impossible_joints(&self, joints: &[Option<Vector3<f64>>]) -> Vec<usize> {
        let too_long = self.too_long(joints);
        let shared = |j: usize| {
            too_long
                .iter()
                .filter(|&&(x, y, _)| x == j || y == j)
                .count()
                > 1
        };
        let mut dropped: Vec<usize> = too_long
            .iter()
            .filter_map(|&(a, b, limb)| {
                if shared(a) {
                    Some(a)
                } else if shared(b) {
                    Some(b)
                } else {
                    limb.then_some(b)
                }
            })
            .collect();
        dropped.sort_unstable();
        dropped.dedup();
        dropped
    }

    /// Whether `joints` (rig units) can be one body: not when the bones longer
    /// than their limits do not all share one joint. One wrong joint of a real
    /// person (an outlier, a guess behind an occluder) makes only bones that meet
    /// at it too long; two people's joints put together make bones all over the
    /// body too long (both upper arms and the shoulders, say).
    pub fn admits(&self, joints: &[Option<Vector3<f64>>]) -> bool {
        let too_long = self.too_long(joints);
        match too_long.first() {
            None => true,
            Some(&(a, b, _)) => [a, b]
                .iter()
                .any(|&j| too_long.iter().all(|&(x, y, _)| x == j || y == j)),
        }
    }
}

/// The associator of one rig: cameras and settings.
pub struct Associator<'a> {
    cameras: &'a [Camera],
    params: AssociationParams,
    body: Option<BodyLimits>,
}

impl<'a> Associator<'a> {
    pub fn new(cameras: &'a [Camera], params: AssociationParams) -> Self {
        Associator {
            cameras,
            params,
            body: None,
        }
    }

    /// Refuses every hypothesis whose consistent joints make a bone longer than
    /// `body` allows (`None`: no such test, e.g. a rig of unknown units).
    pub fn with_body_limits(mut self, body: Option<BodyLimits>) -> Self {
        self.body = body;
        self
    }

    /// Groups the 2D persons of one frame (`views[camera][person][joint]`, raw
    /// pixels; one entry per camera) into 3D persons.
    pub fn associate<P: AsRef<[Option<[f64; 2]>]>>(&self, views: &[Vec<P>]) -> FrameAssociation {
        let prepared: Vec<Vec<Prepared>> = self
            .cameras
            .iter()
            .zip(views)
            .map(|(camera, persons)| {
                persons
                    .iter()
                    .map(|p| Prepared::new(camera, p.as_ref()))
                    .collect()
            })
            .collect();
        let mut used: Vec<Vec<bool>> = prepared.iter().map(|p| vec![false; p.len()]).collect();
        // Most views a seed can grow to first, then least cost: once a
        // hypothesis with V views is grown, seeds that cannot reach V need not be.
        let mut bounded: Vec<(usize, Group)> = self
            .seeds(&prepared)
            .into_iter()
            .map(|seed| (self.view_bound(&prepared, &seed), seed))
            .collect();
        bounded.sort_by(|(bound_a, a), (bound_b, b)| {
            bound_b.cmp(bound_a).then(a.cost.total_cmp(&b.cost))
        });
        let (bounds, seeds): (Vec<usize>, Vec<Group>) = bounded.into_iter().unzip();
        // Grown lazily: a seed whose two persons are both in a hypothesis already
        // grown this round would grow into it again, so it waits.
        let mut grown: Vec<Option<Group>> = vec![None; seeds.len()];
        let mut rejected = vec![false; seeds.len()];
        let mut groups: Vec<Group> = Vec::new();
        loop {
            let mut candidates: Vec<usize> = Vec::new();
            let mut most_views = 0;
            for i in 0..seeds.len() {
                if bounds[i] < most_views {
                    break;
                }
                if rejected[i] || takes_used(&seeds[i], &used) {
                    continue;
                }
                if grown[i].as_ref().is_some_and(|h| takes_used(h, &used)) {
                    grown[i] = None;
                }
                if grown[i].is_none() {
                    let covered = candidates
                        .iter()
                        .filter_map(|&c| grown[c].as_ref())
                        .any(|h| contains_members(h, &seeds[i]));
                    if covered {
                        continue;
                    }
                    grown[i] = Some(self.grow(&prepared, &seeds[i], &used));
                }
                most_views = most_views.max(grown[i].as_ref().map_or(0, Group::view_count));
                candidates.push(i);
            }
            let mut best: Option<usize> = None;
            for &i in &candidates {
                let better = match (best, &grown[i]) {
                    (_, None) => false,
                    (None, Some(_)) => true,
                    (Some(b), Some(h)) => grown[b].as_ref().is_none_or(|hb| h.better_than(hb)),
                };
                if better {
                    best = Some(i);
                }
            }
            let Some(best) = best else { break };
            let Some(accepted) = grown[best].take() else {
                break;
            };
            if accepted.view_count() == 2 && !self.plausible_pair(&prepared, &accepted, &groups) {
                rejected[best] = true;
                continue;
            }
            for (view, member) in accepted.members.iter().enumerate() {
                if let Some(person) = member {
                    used[view][*person] = true;
                }
            }
            groups.push(Group {
                joints: self.consistent_joints(&prepared, &accepted),
                members: accepted.members,
                cost: accepted.cost,
            });
        }
        let unmatched = unmatched_persons(&prepared, &used, self.params.min_common_joints);
        FrameAssociation { groups, unmatched }
    }

    /// Whether a person seen by two views only is believable: two views always
    /// agree along their epipolar lines, so a pair must also not duplicate a
    /// person already found with more views, and every further camera it would
    /// be in view of must show some person where it would be (who may hide it).
    fn plausible_pair(&self, prepared: &[Vec<Prepared>], pair: &Group, accepted: &[Group]) -> bool {
        if prepared.len() < 3 {
            return true;
        }
        let joints = self.consistent_joints(prepared, pair);
        let size = box_diagonal(&joints);
        let duplicates = accepted.iter().any(|group| {
            median_distance(&joints, &group.joints, 1)
                .is_some_and(|d| d < DUPLICATE_FRACTION * size)
        });
        if duplicates || self.takes_an_unseen_view(prepared, pair, accepted) {
            return false;
        }
        prepared.iter().enumerate().all(|(view, persons)| {
            if pair.members[view].is_some() {
                return true;
            }
            let camera = &self.cameras[view];
            let projected: Vec<Option<Vector2<f64>>> = joints
                .iter()
                .map(|j| {
                    let pixel = camera.project_undistorted(j.as_ref()?).ok()?;
                    let inside = pixel.x >= 0.0
                        && pixel.y >= 0.0
                        && pixel.x <= f64::from(camera.width())
                        && pixel.y <= f64::from(camera.height());
                    inside.then_some(pixel)
                })
                .collect();
            let inside = projected.iter().flatten().count();
            if 2 * inside < joints.iter().flatten().count() {
                return true;
            }
            let Some(expected) = PixelBox::of(&projected) else {
                return true;
            };
            persons.iter().any(|person| {
                PixelBox::of(&person.undistorted)
                    .is_some_and(|b| expected.covered_fraction(&b) >= MIN_COVERED_FRACTION)
            })
        })
    }

    /// Whether a member of the pair is, by its cost, a person found with more
    /// views where that person's own match is missing: that 2D person is the
    /// accepted one seen wrongly (occluded, partly replaced), and pairing it with
    /// someone else's view (a bystander's, whose rays meet it along an epipolar
    /// line) would make a person who is not there.
    fn takes_an_unseen_view(
        &self,
        prepared: &[Vec<Prepared>],
        pair: &Group,
        accepted: &[Group],
    ) -> bool {
        let loose = UNSEEN_VIEW_FACTOR * self.params.max_relative_error;
        pair.members.iter().enumerate().any(|(view, member)| {
            let Some(person) = member.and_then(|p| prepared[view].get(p)) else {
                return false;
            };
            accepted
                .iter()
                .filter(|group| group.members[view].is_none())
                .any(|group| {
                    self.member_cost(view, person, &group.joints)
                        .is_some_and(|cost| cost <= loose)
                })
        })
    }

    /// Every consistent pair of persons in two views, as a two-member hypothesis.
    fn seeds(&self, prepared: &[Vec<Prepared>]) -> Vec<Group> {
        let views = prepared.len();
        let mut seeds = Vec::new();
        for first in 0..views {
            for second in first + 1..views {
                for (a, pa) in prepared[first].iter().enumerate() {
                    if pa.valid < self.params.min_common_joints {
                        continue;
                    }
                    for (b, pb) in prepared[second].iter().enumerate() {
                        if pb.valid < self.params.min_common_joints
                            || !self.centroids_agree((first, pa), (second, pb))
                        {
                            continue;
                        }
                        let mut members = vec![None; views];
                        members[first] = Some(a);
                        members[second] = Some(b);
                        if let Some(seed) = self.hypothesis(prepared, members) {
                            seeds.push(seed);
                        }
                    }
                }
            }
        }
        seeds
    }

    /// Most views a seed can grow to: its own, plus every further view with a
    /// person whose keypoint mean is near where the seed's 3D mean projects.
    fn view_bound(&self, prepared: &[Vec<Prepared>], seed: &Group) -> usize {
        let Some(centre) = mean_point(&seed.joints) else {
            return seed.view_count();
        };
        let reachable = prepared
            .iter()
            .enumerate()
            .filter(|(view, persons)| {
                seed.members[*view].is_none()
                    && self
                        .expected_centre(*view, &centre)
                        .is_some_and(|e| persons.iter().any(|p| centroid_near(&e, p)))
            })
            .count();
        seed.view_count() + reachable
    }

    /// Where a 3D mean projects in a view (undistorted pixels).
    fn expected_centre(&self, view: usize, centre: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.cameras[view].project_undistorted(centre).ok()
    }

    /// A cheap first test of a pair: the rays through the two persons' keypoint
    /// means nearly meet (they would for one person, up to its pose).
    fn centroids_agree(&self, (va, a): (usize, &Prepared), (vb, b): (usize, &Prepared)) -> bool {
        let (Some((ca, ray_a)), Some((cb, ray_b))) = (a.centroid, b.centroid) else {
            return false;
        };
        let Some(point) = intersect_rays(&[ray_a, ray_b]) else {
            return false;
        };
        [(va, ca, a.size), (vb, cb, b.size)]
            .iter()
            .all(|(view, centre, size)| {
                self.cameras[*view]
                    .project_undistorted(&point)
                    .is_ok_and(|pixel| (pixel - centre).norm() <= CENTROID_GATE * size)
            })
    }

    /// The hypothesis of these members, if every member is consistent with it.
    fn hypothesis(&self, prepared: &[Vec<Prepared>], members: Vec<Option<usize>>) -> Option<Group> {
        let joints = self.triangulate(prepared, &members);
        let mut total = 0.0;
        for (view, member) in members.iter().enumerate() {
            let Some(person) = member else { continue };
            let cost = self.member_cost(view, &prepared[view][*person], &joints)?;
            if cost > self.params.max_relative_error {
                return None;
            }
            total += cost;
        }
        let count = members.iter().flatten().count();
        let group = Group {
            cost: total / count as f64,
            members,
            joints,
        };
        let plausible = self
            .body
            .as_ref()
            .is_none_or(|body| body.admits(&self.consistent_joints(prepared, &group)));
        plausible.then_some(group)
    }

    /// Adds, one view at a time, the unused person that fits the hypothesis best.
    fn grow(&self, prepared: &[Vec<Prepared>], seed: &Group, used: &[Vec<bool>]) -> Group {
        let mut current = seed.clone();
        loop {
            let mut best: Option<(f64, usize, usize)> = None;
            let Some(centre) = mean_point(&current.joints) else {
                return current;
            };
            for (view, persons) in prepared.iter().enumerate() {
                if current.members[view].is_some() {
                    continue;
                }
                let Some(expected) = self.expected_centre(view, &centre) else {
                    continue;
                };
                let mut projected = None;
                for (person, candidate) in persons.iter().enumerate() {
                    if used[view][person] || !centroid_near(&expected, candidate) {
                        continue;
                    }
                    let projected =
                        projected.get_or_insert_with(|| self.projected(view, &current.joints));
                    let Some(cost) = self.projected_cost(candidate, projected) else {
                        continue;
                    };
                    if cost <= self.params.max_relative_error
                        && best.is_none_or(|(best_cost, _, _)| cost < best_cost)
                        && (current.view_count() < MIN_SCALE_TEST_VIEWS
                            || same_scale(candidate, projected))
                    {
                        best = Some((cost, view, person));
                    }
                }
            }
            let Some((_, view, person)) = best else {
                return current;
            };
            let mut members = current.members.clone();
            members[view] = Some(person);
            match self.hypothesis(prepared, members) {
                Some(next) => current = next,
                None => return current,
            }
        }
    }

    /// Per joint, the intersection of the members' rays, leaving out (one at a
    /// time, while three or more remain) the ray whose person the point
    /// reprojects farthest from, when that is beyond the threshold: one view's
    /// wrong keypoint does not drag the others' point.
    fn triangulate(
        &self,
        prepared: &[Vec<Prepared>],
        members: &[Option<usize>],
    ) -> Vec<Option<Vector3<f64>>> {
        let joints = prepared
            .iter()
            .flatten()
            .map(|p| p.rays.len())
            .next()
            .unwrap_or(0);
        let mut observed: Vec<(usize, &Prepared)> = Vec::with_capacity(members.len());
        let mut rays = Vec::with_capacity(members.len());
        (0..joints)
            .map(|joint| {
                observed.clear();
                for (view, member) in members.iter().enumerate() {
                    if let Some(person) = member.map(|p| &prepared[view][p]) {
                        if person.rays[joint].is_some() {
                            observed.push((view, person));
                        }
                    }
                }
                loop {
                    rays.clear();
                    rays.extend(observed.iter().filter_map(|(_, p)| p.rays[joint]));
                    let point = intersect_rays(&rays)?;
                    if observed.len() < 3 {
                        return Some(point);
                    }
                    let (worst, error) = observed
                        .iter()
                        .enumerate()
                        .map(|(i, (view, person))| {
                            (i, self.joint_error(*view, person, joint, &point))
                        })
                        .max_by(|a, b| a.1.total_cmp(&b.1))?;
                    if error <= self.params.max_relative_error {
                        return Some(point);
                    }
                    observed.swap_remove(worst);
                }
            })
            .collect()
    }

    /// The hypothesis' joints that every member that saw them agrees with (within
    /// twice the threshold): the rough 3D others may rely on, without the points
    /// that two disagreeing rays put metres away.
    fn consistent_joints(
        &self,
        prepared: &[Vec<Prepared>],
        hypothesis: &Group,
    ) -> Vec<Option<Vector3<f64>>> {
        let limit = CONSISTENT_FACTOR * self.params.max_relative_error;
        hypothesis
            .joints
            .iter()
            .enumerate()
            .map(|(joint, point)| {
                let point = point.as_ref()?;
                let agreed = hypothesis.members.iter().enumerate().all(|(view, member)| {
                    member.is_none_or(|p| {
                        let person = &prepared[view][p];
                        person.undistorted[joint].is_none()
                            || self.joint_error(view, person, joint, point) <= limit
                    })
                });
                agreed.then_some(*point)
            })
            .collect()
    }

    /// A joint's reprojection error in a person's view, relative to its size.
    fn joint_error(
        &self,
        view: usize,
        person: &Prepared,
        joint: usize,
        point: &Vector3<f64>,
    ) -> f64 {
        match (
            person.undistorted[joint],
            self.cameras[view].project_undistorted(point),
        ) {
            (Some(observed), Ok(pixel)) => (pixel - observed).norm() / person.size,
            _ => BEHIND_CAMERA_ERROR,
        }
    }

    /// The cost of a person as a member of 3D joints: its joint errors'
    /// [`MEMBER_QUANTILE`] (their median when that is far off), relative to its
    /// size; `None` when they share too few joints.
    fn member_cost(
        &self,
        view: usize,
        person: &Prepared,
        joints: &[Option<Vector3<f64>>],
    ) -> Option<f64> {
        self.projected_cost(person, &self.projected(view, joints))
    }

    /// Where 3D joints project in a view: per joint, `None` without a point,
    /// `Some(None)` behind the camera, else the undistorted pixel. Every
    /// candidate of a view is measured against one projection.
    fn projected(
        &self,
        view: usize,
        joints: &[Option<Vector3<f64>>],
    ) -> Vec<Option<Option<Vector2<f64>>>> {
        let camera = &self.cameras[view];
        joints
            .iter()
            .map(|point| point.as_ref().map(|p| camera.project_undistorted(p).ok()))
            .collect()
    }

    /// [`Self::member_cost`] of a person against joints already projected into its view.
    fn projected_cost(
        &self,
        person: &Prepared,
        projected: &[Option<Option<Vector2<f64>>>],
    ) -> Option<f64> {
        // On the stack for skeletons up to STACK_JOINTS joints (every one in use).
        let (mut on_stack, mut on_heap) = ([0.0; STACK_JOINTS], Vec::new());
        let buffer = scratch(&mut on_stack, &mut on_heap, projected.len(), 0.0);
        let mut count = 0;
        for (pixel, observed) in projected.iter().zip(&person.undistorted) {
            let (Some(pixel), Some(observed)) = (pixel, observed) else {
                continue;
            };
            buffer[count] = match pixel {
                Some(pixel) => (pixel - observed).norm() / person.size,
                None => BEHIND_CAMERA_ERROR,
            };
            count += 1;
        }
        if count < self.params.min_common_joints {
            return None;
        }
        let (cost, median) = lower_quantiles(&mut buffer[..count], MEMBER_QUANTILE, 0.5);
        Some(if median > MEDIAN_FACTOR * self.params.max_relative_error {
            median
        } else {
            cost
        })
    }
}

/// Whether a view's person has the size the hypothesis has there: the median,
/// over pairs of joints both have, of its distance over the projected distance
/// is within [`MAX_SCALE_RATIO`] of 1. A person who lines up with the hypothesis
/// in that view but stands a metre nearer or farther (a bystander in front of an
/// actor the camera cannot see) is that much larger or smaller. Without enough
/// pairs there is no test.
fn same_scale(person: &Prepared, projected: &[Option<Option<Vector2<f64>>>]) -> bool {
    // On the stack for skeletons up to STACK_JOINTS joints, as `projected_cost`.
    let zero = (Vector2::zeros(), Vector2::zeros());
    let (mut points_on_stack, mut points_on_heap) = ([zero; STACK_JOINTS], Vec::new());
    let points = scratch(
        &mut points_on_stack,
        &mut points_on_heap,
        projected.len(),
        zero,
    );
    let mut count = 0;
    for (observed, projected) in person.undistorted.iter().zip(projected) {
        if let (Some(observed), Some(Some(projected))) = (observed, projected) {
            points[count] = (*observed, *projected);
            count += 1;
        }
    }
    let points = &points[..count];
    let pairs = count * count.saturating_sub(1) / 2;
    let (mut ratios_on_stack, mut ratios_on_heap) = ([0.0; STACK_SCALE_PAIRS], Vec::new());
    let ratios = scratch(&mut ratios_on_stack, &mut ratios_on_heap, pairs, 0.0);
    let shortest = MIN_SCALE_PAIR_FRACTION * person.size;
    let mut kept = 0;
    for (i, (oi, pi)) in points.iter().enumerate() {
        for (oj, pj) in &points[i + 1..] {
            let expected = (pi - pj).norm();
            if expected >= shortest {
                ratios[kept] = (oi - oj).norm() / expected;
                kept += 1;
            }
        }
    }
    if kept < MIN_SCALE_PAIRS {
        return true;
    }
    median(&mut ratios[..kept]).is_none_or(|r| r.ln().abs() <= MAX_SCALE_RATIO.ln())
}

/// Largest ratio of a member's size to the hypothesis' projected size (either
/// way): a person 1 m nearer than one 4 m from the camera is 1.33 times its size.
/// On the synthetic multi-person set 1.25–1.35 all give the same answer; 1.2 and
/// below refuse real views of actors (two id switches).
const MAX_SCALE_RATIO: f64 = 1.3;
/// Joint pairs projected closer than this fraction of the person's size are not
/// used for its scale (their ratio is mostly noise).
const MIN_SCALE_PAIR_FRACTION: f64 = 0.2;
/// Fewest views a hypothesis needs before its size is trusted for the scale
/// test: two views' rays that meet at a narrow angle leave its depth loose.
const MIN_SCALE_TEST_VIEWS: usize = 3;
/// Fewest joint pairs a scale test needs.
const MIN_SCALE_PAIRS: usize = 6;
/// Joint pairs of a scale test held on the stack (all pairs of 23 joints).
const STACK_SCALE_PAIRS: usize = 253;

/// Whether a person's keypoint mean is near where a 3D mean projects.
fn centroid_near(expected: &Vector2<f64>, person: &Prepared) -> bool {
    person
        .centroid
        .is_some_and(|(mean, _)| (expected - mean).norm() <= CENTROID_GATE * person.size)
}

fn takes_used(hypothesis: &Group, used: &[Vec<bool>]) -> bool {
    hypothesis
        .members
        .iter()
        .enumerate()
        .any(|(view, member)| member.is_some_and(|p| used[view][p]))
}

/// Whether every person of `seed` is in `hypothesis`.
fn contains_members(hypothesis: &Group, seed: &Group) -> bool {
    seed.members
        .iter()
        .zip(&hypothesis.members)
        .all(|(s, h)| s.is_none() || s == h)
}

fn unmatched_persons(
    prepared: &[Vec<Prepared>],
    used: &[Vec<bool>],
    min_common_joints: usize,
) -> Vec<(usize, usize, Unmatched)> {
    let mut unmatched = Vec::new();
    for (view, persons) in prepared.iter().enumerate() {
        for (person, p) in persons.iter().enumerate() {
            if used[view][person] {
                continue;
            }
            let why = if p.valid < min_common_joints {
                Unmatched::TooFewKeypoints
            } else {
                Unmatched::NoMatch
            };
            unmatched.push((view, person, why));
        }
    }
    unmatched
}

/// The `low` and `high` quantiles (0 ≤ low ≤ high ≤ 1, nearest rank below) of a
/// non-empty list, which it leaves sorted.
fn lower_quantiles(values: &mut [f64], low: f64, high: f64) -> (f64, f64) {
    sort_small(values);
    let rank = |q: f64| ((values.len() - 1) as f64 * q).floor() as usize;
    (values[rank(low)], values[rank(high)])
}

/// Sorts a skeleton's worth of values in place (insertion sort: for a few
/// dozen values it beats a general sort or two selections).
fn sort_small(values: &mut [f64]) {
    for i in 1..values.len() {
        let value = values[i];
        let mut j = i;
        while j > 0 && values[j - 1].total_cmp(&value).is_gt() {
            values[j] = values[j - 1];
            j -= 1;
        }
        values[j] = value;
    }
}

/// Joints whose member errors fit in a stack buffer (more: one allocation).
const STACK_JOINTS: usize = 64;

/// `len` values of scratch space: the front of `on_stack` when it is long enough,
/// else `on_heap` grown to `len` (filled with `fill`).
fn scratch<'a, T: Copy>(
    on_stack: &'a mut [T],
    on_heap: &'a mut Vec<T>,
    len: usize,
    fill: T,
) -> &'a mut [T] {
    if len <= on_stack.len() {
        &mut on_stack[..len]
    } else {
        on_heap.resize(len, fill);
        on_heap
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigfit::testing::ring;

    /// 12 joints of a standing person whose feet are at `(x, y, 0)`, mm.
    fn body(x: f64, y: f64, lean: f64) -> Vec<Vector3<f64>> {
        let template = [
            [0.0, 0.0, 1650.0],
            [-180.0, 0.0, 1420.0],
            [180.0, 0.0, 1420.0],
            [-220.0, 40.0, 1120.0],
            [220.0, -40.0, 1120.0],
            [-240.0, 90.0, 850.0],
            [240.0, -60.0, 860.0],
            [-110.0, 0.0, 950.0],
            [110.0, 0.0, 950.0],
            [-120.0, 60.0, 500.0],
            [120.0, -30.0, 500.0],
            [-120.0, 0.0, 80.0],
        ];
        template
            .iter()
            .map(|[a, b, z]| Vector3::new(x + a + lean * z / 1000.0, y + b, *z))
            .collect()
    }

    fn observe(camera: &Camera, points: &[Vector3<f64>]) -> Vec<Option<[f64; 2]>> {
        points
            .iter()
            .map(|p| {
                camera
                    .project(p)
                    .ok()
                    .filter(|px| camera.contains_pixel(px))
                    .map(|px| [px.x, px.y])
            })
            .collect()
    }

    /// Every camera's view of the bodies, each view's persons in a rotated order;
    /// returns the views and, per view, the body of each listed person.
    fn scene(
        cameras: &[Camera],
        bodies: &[Vec<Vector3<f64>>],
    ) -> (Vec<Vec<Vec<Option<[f64; 2]>>>>, Vec<Vec<usize>>) {
        let mut views = Vec::new();
        let mut owners = Vec::new();
        for (v, camera) in cameras.iter().enumerate() {
            let order: Vec<usize> = (0..bodies.len()).map(|i| (i + v) % bodies.len()).collect();
            views.push(order.iter().map(|&b| observe(camera, &bodies[b])).collect());
            owners.push(order);
        }
        (views, owners)
    }

    /// The body each group stands for, checking that every member is that body.
    fn group_bodies(association: &FrameAssociation, owners: &[Vec<usize>]) -> Vec<usize> {
        association
            .groups
            .iter()
            .map(|group| {
                let bodies: Vec<usize> = group
                    .members
                    .iter()
                    .enumerate()
                    .filter_map(|(v, m)| m.map(|p| owners[v][p]))
                    .collect();
                assert!(
                    bodies.windows(2).all(|w| w[0] == w[1]),
                    "mixed group {bodies:?}"
                );
                bodies[0]
            })
            .collect()
    }

    /// The joint names of [`body`]'s template: COCO-17 without the eyes, the ears
    /// and the right ankle.
    fn body_joint_names() -> Vec<String> {
        let left_out = [
            "left_eye",
            "right_eye",
            "left_ear",
            "right_ear",
            "right_ankle",
        ];
        crate::skeleton::coco17_names()
            .into_iter()
            .filter(|n| !left_out.contains(&n.as_str()))
            .collect()
    }

    fn scaled(points: &[Vector3<f64>], factor: f64) -> Vec<Vector3<f64>> {
        points.iter().map(|p| p * factor).collect()
    }

    #[test]
    fn units_convert_to_metres_and_unknown_units_give_no_limits() {
        assert_eq!(metres_per_unit("mm"), Some(0.001));
        assert_eq!(metres_per_unit(" M "), Some(1.0));
        assert_eq!(metres_per_unit("cm"), Some(0.01));
        assert_eq!(metres_per_unit("unknown"), None);
        assert!(BodyLimits::for_joints(&body_joint_names(), "unknown").is_none());
        assert!(BodyLimits::for_joints(&["nose".to_string()], "mm").is_none());
    }

    #[test]
    fn a_human_body_is_admitted_in_any_unit_and_a_giant_is_not() {
        let names = body_joint_names();
        let person: Vec<Option<Vector3<f64>>> = body(0.0, 0.0, 0.2).into_iter().map(Some).collect();
        let in_metres: Vec<Option<Vector3<f64>>> =
            person.iter().map(|p| p.map(|p| p / 1000.0)).collect();
        let mm = BodyLimits::for_joints(&names, "mm").expect("limits");
        let m = BodyLimits::for_joints(&names, "m").expect("limits");
        assert!(mm.admits(&person) && m.admits(&in_metres));
        assert!(!m.admits(&person), "a body in mm read as metres is a giant");
        let giant: Vec<Option<Vector3<f64>>> = person.iter().map(|p| p.map(|p| p * 3.0)).collect();
        assert!(!mm.admits(&giant));
        // one wrong joint of a real person (a far-off elbow: both its bones too
        // long) is not two people ...
        let mut one_wrong = person.clone();
        one_wrong[3] = one_wrong[3].map(|p| p + Vector3::new(0.0, 900.0, 0.0));
        assert!(mm.admits(&one_wrong));
        // ... but too-long bones that meet nowhere are: both upper arms and the
        // shoulders of a giant seen from its shoulders and elbows only
        let mut upper_body = giant.clone();
        for joint in upper_body.iter_mut().skip(5) {
            *joint = None;
        }
        assert!(!mm.admits(&upper_body));
    }

    #[test]
    fn a_joint_no_body_could_have_is_the_one_its_too_long_bones_point_to() {
        let names = body_joint_names();
        let mm = BodyLimits::for_joints(&names, "mm").expect("limits");
        let person: Vec<Option<Vector3<f64>>> = body(0.0, 0.0, 0.2).into_iter().map(Some).collect();
        assert!(mm.impossible_joints(&person).is_empty());
        let moved = |joint: usize| {
            let mut p = person.clone();
            p[joint] = p[joint].map(|q| q + Vector3::new(0.0, 900.0, 0.0));
            p
        };
        // a far-off elbow (index 3) makes both its bones too long: the elbow goes
        assert_eq!(mm.impossible_joints(&moved(3)), vec![3]);
        // a far-off wrist (index 5) makes its forearm too long: the wrist goes
        assert_eq!(mm.impossible_joints(&moved(5)), vec![5]);
        // the same person in metres is judged in metres
        let in_metres: Vec<Option<Vector3<f64>>> =
            moved(5).iter().map(|p| p.map(|p| p / 1000.0)).collect();
        let m = BodyLimits::for_joints(&names, "m").expect("limits");
        assert_eq!(m.impossible_joints(&in_metres), vec![5]);
    }

    #[test]
    fn a_group_no_body_could_make_is_refused_with_the_rig_units_and_kept_without() {
        let cameras = ring(4);
        let giant = scaled(&body(0.0, 0.0, 0.0), 2.5);
        let (views, _) = scene(&cameras, std::slice::from_ref(&giant));
        let plain = Associator::new(&cameras, AssociationParams::default()).associate(&views);
        assert_eq!(plain.groups.len(), 1, "geometry alone takes the giant");
        let limits = BodyLimits::for_joints(&body_joint_names(), "mm");
        let checked = Associator::new(&cameras, AssociationParams::default())
            .with_body_limits(limits.clone())
            .associate(&views);
        assert!(checked.groups.is_empty(), "{:?}", checked.groups);
        // a real person in the same scene is still found
        let (views, _) = scene(&cameras, &[body(0.0, 0.0, 0.0)]);
        let person = Associator::new(&cameras, AssociationParams::default())
            .with_body_limits(limits)
            .associate(&views);
        assert_eq!(person.groups.len(), 1);
        assert_eq!(person.groups[0].view_count(), 4);
    }

    #[test]
    fn five_people_side_by_side_are_each_found_in_every_view() {
        let cameras = ring(4);
        let bodies: Vec<_> = (0..5)
            .map(|i| body(-1200.0 + 600.0 * i as f64, 100.0 * (i % 2) as f64, 0.0))
            .collect();
        let (views, owners) = scene(&cameras, &bodies);
        let association = Associator::new(&cameras, AssociationParams::default()).associate(&views);
        let mut found = group_bodies(&association, &owners);
        found.sort();
        assert_eq!(found, vec![0, 1, 2, 3, 4]);
        assert!(association.groups.iter().all(|g| g.view_count() == 4));
        assert!(association.unmatched.is_empty());
        // The rough 3D is the truth (exact projections, no noise).
        for group in &association.groups {
            let body = owners[0][group.members[0].unwrap()];
            for (joint, truth) in group.joints.iter().zip(&bodies[body]) {
                assert!((joint.unwrap() - truth).norm() < 1e-6);
            }
        }
    }

    #[test]
    fn people_a_shoulder_width_apart_are_not_mixed() {
        let cameras = ring(4);
        let bodies = vec![body(0.0, -200.0, 0.0), body(150.0, 200.0, 100.0)];
        let (views, owners) = scene(&cameras, &bodies);
        let association = Associator::new(&cameras, AssociationParams::default()).associate(&views);
        let mut found = group_bodies(&association, &owners);
        found.sort();
        assert_eq!(found, vec![0, 1]);
    }

    #[test]
    fn a_view_of_another_size_than_the_hypothesis_is_another_person() {
        let camera = &ring(4)[0];
        let points = body(0.0, 0.0, 0.0);
        let person = Prepared::new(camera, &observe(camera, &points));
        let centre = person.centroid.expect("a centroid").0;
        let projected = |scale: f64| -> Vec<Option<Option<Vector2<f64>>>> {
            person
                .undistorted
                .iter()
                .map(|p| p.map(|p| Some(centre + (p - centre) * scale)))
                .collect()
        };
        assert!(same_scale(&person, &projected(1.0)));
        assert!(same_scale(&person, &projected(1.1)));
        assert!(same_scale(&person, &projected(0.9)));
        assert!(
            !same_scale(&person, &projected(1.5)),
            "a person nearer the camera"
        );
        assert!(
            !same_scale(&person, &projected(0.6)),
            "a person farther away"
        );
        // three joints make three pairs: too few to judge
        let few: Vec<Option<Option<Vector2<f64>>>> = projected(1.5)
            .into_iter()
            .enumerate()
            .map(|(j, p)| if j < 3 { p } else { None })
            .collect();
        assert!(same_scale(&person, &few));
    }

    #[test]
    fn a_pair_is_refused_when_it_takes_a_found_persons_view_that_person_lacks() {
        let cameras = ring(4);
        let actor = body(0.0, 0.0, 0.0);
        let other = body(1800.0, 900.0, 0.0);
        let (mut views, _) = scene(&cameras, &[actor.clone(), other.clone()]);
        // cam03 sees the actor 12 % of its size lower: beyond the threshold its
        // group grows by (10 %), within the looser one a view's person is
        // judged by (15 %).
        let index = |view: usize, body: &[Vector3<f64>]| {
            views[view]
                .iter()
                .position(|p| *p == observe(&cameras[view], body))
                .expect("listed")
        };
        let (actor_in_3, other_in_3) = (index(3, &actor), index(3, &other));
        let (actor_in_0, other_in_0) = (index(0, &actor), index(0, &other));
        let actor_members: Vec<Option<usize>> =
            (0..4).map(|v| (v < 3).then(|| index(v, &actor))).collect();
        let size = Prepared::new(&cameras[3], &views[3][actor_in_3]).size;
        for keypoint in views[3][actor_in_3].iter_mut().flatten() {
            keypoint[1] += 0.12 * size;
        }
        let associator = Associator::new(&cameras, AssociationParams::default());
        let prepared: Vec<Vec<Prepared>> = cameras
            .iter()
            .zip(&views)
            .map(|(camera, persons)| persons.iter().map(|p| Prepared::new(camera, p)).collect())
            .collect();
        let found = associator
            .hypothesis(&prepared, actor_members)
            .expect("the actor in three views");
        let pair = |first: usize, third: usize| Group {
            members: vec![Some(first), None, None, Some(third)],
            joints: vec![None; actor.len()],
            cost: 0.0,
        };
        let accepted = std::slice::from_ref(&found);
        assert!(associator.takes_an_unseen_view(
            &prepared,
            &pair(other_in_0, actor_in_3),
            accepted
        ));
        assert!(
            !associator.takes_an_unseen_view(&prepared, &pair(actor_in_0, other_in_3), accepted),
            "cam00's member is the actor's, but the actor has one there"
        );
        assert!(!associator.takes_an_unseen_view(
            &prepared,
            &pair(other_in_0, other_in_3),
            accepted
        ));
    }

    #[test]
    fn a_person_seen_by_one_view_makes_no_group_and_a_hidden_view_is_tolerated() {
        let cameras = ring(4);
        let bodies = vec![body(-500.0, 0.0, 0.0), body(500.0, 0.0, 0.0)];
        let (mut views, owners) = scene(&cameras, &bodies);
        // cam02 looks along +x: body 0 stands in front of body 1 and hides it.
        let hidden = owners[2].iter().position(|&b| b == 1).unwrap();
        views[2].remove(hidden);
        // A bystander near the rig's edge, in view 0 only.
        let bystander = observe(&cameras[0], &body(2600.0, 300.0, 0.0));
        assert!(bystander.iter().flatten().count() > 6);
        views[0].push(bystander);
        let association = Associator::new(&cameras, AssociationParams::default()).associate(&views);
        let counts: Vec<usize> = association.groups.iter().map(Group::view_count).collect();
        assert_eq!(counts, vec![4, 3]);
        assert_eq!(association.unmatched, vec![(0, 2, Unmatched::NoMatch)]);
    }

    #[test]
    fn a_pair_that_further_views_should_see_and_do_not_is_not_believed() {
        let cameras = ring(4);
        let bodies = vec![body(-500.0, 0.0, 0.0), body(500.0, 0.0, 0.0)];
        let (mut views, owners) = scene(&cameras, &bodies);
        // Body 1 only in cam00 and cam01: cam03 sees it unhidden, and has nobody there.
        for v in 2..4 {
            let p = owners[v].iter().position(|&b| b == 1).unwrap();
            views[v].remove(p);
        }
        let association = Associator::new(&cameras, AssociationParams::default()).associate(&views);
        let counts: Vec<usize> = association.groups.iter().map(Group::view_count).collect();
        assert_eq!(counts, vec![4]);
        let mut unmatched: Vec<usize> = association.unmatched.iter().map(|u| u.0).collect();
        unmatched.sort();
        assert_eq!(unmatched, vec![0, 1]);
    }

    #[test]
    fn noise_within_the_threshold_keeps_the_groups_and_a_duplicate_is_left_over() {
        let cameras = ring(4);
        let bodies: Vec<_> = (0..3)
            .map(|i| body(-900.0 + 900.0 * i as f64, 0.0, 0.0))
            .collect();
        let (mut views, owners) = scene(&cameras, &bodies);
        let mut state = 11u64;
        for person in views.iter_mut().flatten() {
            for point in person.iter_mut().flatten() {
                for x in point.iter_mut() {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                    *x += ((state >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 8.0;
                }
            }
        }
        // Two keypoints only: too few to match.
        views[1].push(
            vec![Some([10.0, 10.0]), Some([20.0, 30.0])]
                .into_iter()
                .chain(std::iter::repeat_n(None, 10))
                .collect(),
        );
        let duplicate = views[2][0].clone();
        views[2].push(duplicate);
        let association = Associator::new(&cameras, AssociationParams::default()).associate(&views);
        let mut found = group_bodies(&association, &owners);
        found.sort();
        assert_eq!(found, vec![0, 1, 2]);
        assert!(association.groups.iter().all(|g| g.view_count() == 4));
        let mut unmatched = association.unmatched.clone();
        unmatched.sort_by_key(|(v, p, _)| (*v, *p));
        assert_eq!(unmatched[0], (1, 3, Unmatched::TooFewKeypoints));
        assert_eq!(unmatched.len(), 2);
        let (view, person, why) = unmatched[1];
        assert_eq!((view, why), (2, Unmatched::NoMatch));
        assert!(person == 0 || person == 3, "one of the two copies is left");
    }

    #[test]
    fn lower_quantiles_are_the_nearest_ranks_below_of_the_sorted_values() {
        let mut random = 0x9e37_79b9_7f4a_7c15_u64;
        for len in 1..=40 {
            let values: Vec<f64> = (0..len)
                .map(|_| {
                    random ^= random << 13;
                    random ^= random >> 7;
                    random ^= random << 17;
                    (random % 1000) as f64 / 7.0
                })
                .collect();
            let mut sorted = values.clone();
            sorted.sort_by(f64::total_cmp);
            let rank = |q: f64| ((len - 1) as f64 * q).floor() as usize;
            let mut scratch = values.clone();
            assert_eq!(
                lower_quantiles(&mut scratch, MEMBER_QUANTILE, 0.5),
                (sorted[rank(MEMBER_QUANTILE)], sorted[rank(0.5)]),
                "{values:?}"
            );
            assert_eq!(scratch, sorted);
        }
    }

    #[test]
    fn empty_views_give_an_empty_answer() {
        let cameras = ring(3);
        let views: Vec<Vec<Vec<Option<[f64; 2]>>>> = vec![Vec::new(); 3];
        let association = Associator::new(&cameras, AssociationParams::default()).associate(&views);
        assert_eq!(association, FrameAssociation::default());
    }
}
