//! Sessions (live capture): the state one capture keeps across requests — the
//! rig it started with, the last frames' 2D keypoints (a bounded ring), which
//! frames are final, the 2D crops being tracked — and the store that bounds
//! them (how many, how idle, how large). Each append solves the frames that
//! became final through the same pipeline as a one-off request; the HTTP layer
//! (and any other front end) only translates requests into these calls.

mod identities;
mod ring;
mod store;

pub use identities::Identities;
pub use ring::{solve_span, FrameRing, RingFull, SolveSpan};
pub use store::{
    owner_of, valid_replica_id, SessionLimits, SessionStore, DEFAULT_MAX_SESSIONS,
    DEFAULT_SESSION_IDLE_S, MAX_REPLICA_ID_LEN,
};

use crate::camera::{Camera, CameraSpec};
use crate::density::ResidualModel;
use crate::estimator::Roi;
use crate::pipeline::{
    missing_view, noise_unstated, rig_cameras, rig_units, solver_3d, validate, validate_joints,
    validate_persons, Clip, PersonsClip, Pipeline, PipelineError, PosesInput, RigCheck, StageTimes,
    ViewImageInput, TAKE_WINDOW_OVERLAP,
};
use crate::schema::{
    FrameInput, Method, SessionFrameOutput, SessionInfo, SessionOptions, SessionPersonsFrameOutput,
    TemporalPriorOutput, TriangulateOptions, TriangulateRequest,
};
use crate::triangulate::mle::ViewKeypoints;

/// Most frames one append may carry.
pub const MAX_APPEND_FRAMES: usize = 240;
/// Largest `lag` and `history` (frames).
pub const MAX_LAG_FRAMES: usize = 120;
pub const MAX_HISTORY_FRAMES: usize = 120;
/// Most bytes of 2D keypoints one session may hold (its frame ring).
pub const MAX_SESSION_BYTES: usize = 8 << 20;
/// Past frames a multi-person session's solves see at least: the frames that
/// carry its people's identities from one solve to the next.
pub const PERSON_HISTORY_FRAMES: usize = 4;
/// Bytes one view's joint takes in the ring (keypoint, sigma, and their slots).
const BYTES_PER_KEYPOINT: usize =
    std::mem::size_of::<Option<[f64; 2]>>() + std::mem::size_of::<[f64; 2]>();

/// Why a session call failed.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("no session `{id}` (never created, deleted, or expired after {idle_s} s idle)")]
    NotFound { id: String, idle_s: f64 },
    /// The session was created by another replica (its id starts with that
    /// replica's id): its requests go there.
    #[error("session `{id}` lives on replica `{owner}`, not on this one (`{replica}`): send its requests to `{owner}`")]
    Elsewhere {
        id: String,
        owner: String,
        replica: String,
    },
    #[error("the server holds its limit of {max} sessions; delete one or wait for one to expire")]
    Full { max: usize },
    #[error("frames {first}..{end} were already received; the next frame is {expected}")]
    Repeated { first: u64, end: u64, expected: u64 },
    #[error("the next frame is {expected}, not {first}: frames {expected}..{first} are missing (send them, with empty views where nothing was seen)")]
    Skipped { first: u64, expected: u64 },
    #[error("rig `{rig}` was rewritten (version {started} → {current}) since the session started; start a new session on it")]
    RigChanged {
        rig: String,
        started: u64,
        current: u64,
    },
    #[error("rig `{rig}` was deleted since the session started")]
    RigDeleted { rig: String },
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    #[error("{frames} frames in one append; at most {MAX_APPEND_FRAMES}")]
    TooManyFrames { frames: usize },
    #[error("the session would hold {bytes} bytes of 2D keypoints; at most {MAX_SESSION_BYTES}")]
    TooLarge { bytes: usize },
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
}

impl SessionError {
    fn invalid(field: &str, message: impl Into<String>) -> Self {
        SessionError::Invalid {
            field: field.to_string(),
            message: message.into(),
        }
    }
}

/// What the frames of a session are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputKind {
    Keypoints,
    Images,
}

impl InputKind {
    pub fn name(self) -> &'static str {
        match self {
            InputKind::Keypoints => "keypoints",
            InputKind::Images => "images",
        }
    }
}

/// The registered rig a session started from, and its version then.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RigVersion {
    pub id: String,
    pub version: u64,
}

/// A session as created: its rig, joints and options, checked.
pub struct SessionSpec {
    pub rig: Option<RigVersion>,
    pub cameras: Vec<CameraSpec>,
    pub joints: Option<Vec<String>>,
    pub options: SessionOptions,
}

/// Whether a session follows one person or everyone in view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    OnePerson,
    Persons,
}

/// The frames an append made final, and what their solve said.
#[derive(Default)]
pub struct Answer {
    /// One-person sessions.
    pub frames: Vec<SessionFrameOutput>,
    /// Multi-person sessions: ids stable over the session while tracked.
    pub persons: Vec<SessionPersonsFrameOutput>,
    pub temporal_prior: Option<TemporalPriorOutput>,
    pub placement_sd: Option<f64>,
    pub warnings: Vec<String>,
    pub stages: StageTimes,
}

/// One append: where its frames start, and whether the take ends with it.
#[derive(Debug, Clone, Copy, Default)]
pub struct AppendAt {
    pub first_index: Option<u64>,
    pub flush: bool,
}

/// One live capture.
pub struct Session {
    pub id: String,
    rig: Option<RigVersion>,
    specs: Vec<CameraSpec>,
    cameras: Vec<Camera>,
    units: String,
    joints: Option<Vec<String>>,
    options: SessionOptions,
    triangulation: TriangulateOptions,
    lag: usize,
    history: usize,
    /// Whether `history` came from the options (else it is the default).
    history_given: bool,
    input: Option<InputKind>,
    shape: Option<Shape>,
    /// `[frame][rig camera][person]` (one person per camera in one-person sessions).
    ring: FrameRing<Vec<Vec<ViewKeypoints>>>,
    identities: Identities,
    /// The first frame not answered yet.
    unanswered: u64,
    noise_unstated: Option<bool>,
    image_density: Option<ResidualModel>,
    /// Per rig camera, the crop the next image is tracked from.
    rois: Vec<Option<Roi>>,
    /// Multi-person image sessions: per rig camera, the crops of the people followed.
    tracked: Vec<Vec<Roi>>,
}

impl Session {
    /// A session over `spec`'s rig, its options checked (`compiler_window`: the
    /// loaded compiler's, for the default history of `upose3d`).
    pub fn new(
        id: String,
        spec: SessionSpec,
        compiler_window: Option<usize>,
    ) -> Result<Self, SessionError> {
        let cameras = rig_cameras(&spec.cameras)?;
        let units = rig_units(&spec.cameras)?;
        if let Some(joints) = &spec.joints {
            validate_joints(joints)?;
        }
        let options = spec.options;
        if let Some(names) = options.unknown_names() {
            return Err(SessionError::invalid(
                "options",
                format!("unknown option(s) {names}"),
            ));
        }

        if options.poses.return_2d {
            return Err(SessionError::invalid(
                "options.return_2d",
                "sessions do not return the 2D results yet",
            ));
        }
        let mut triangulation = options.poses.triangulation();
        triangulation.score_threshold = options.score_threshold;
        let lag = bounded(options.lag.unwrap_or(0), MAX_LAG_FRAMES, "options.lag")?;
        let history = bounded(
            options
                .history
                .unwrap_or_else(|| default_history(&triangulation, compiler_window)),
            MAX_HISTORY_FRAMES,
            "options.history",
        )?;
        let frames = history.max(PERSON_HISTORY_FRAMES) + lag + MAX_APPEND_FRAMES;
        let joints = spec.joints.as_ref().map_or(33, Vec::len).max(1);
        let frame_bytes = cameras.len() * joints * BYTES_PER_KEYPOINT;
        let capacity = frames.min(MAX_SESSION_BYTES / frame_bytes.max(1));
        if capacity < history + lag + 1 {
            return Err(SessionError::invalid(
                "options",
                format!(
                    "history {history} + lag {lag} frames of {} cameras × {joints} joints exceed a session's {} MiB",
                    cameras.len(),
                    MAX_SESSION_BYTES >> 20
                ),
            ));
        }
        Ok(Session {
            id,
            rig: spec.rig,
            rois: vec![None; cameras.len()],
            tracked: vec![Vec::new(); cameras.len()],
            history_given: options.history.is_some(),
            shape: options.poses.has_persons().then_some(Shape::Persons),
            identities: Identities::default(),
            specs: spec.cameras,
            cameras,
            units,
            joints: spec.joints,
            options,
            triangulation,
            lag,
            history,
            input: None,
            ring: FrameRing::new(capacity),
            unanswered: 0,
            noise_unstated: None,
            image_density: None,
        })
    }

    /// The registered rig the session started from.
    pub fn rig(&self) -> Option<&RigVersion> {
        self.rig.as_ref()
    }

    pub fn method(&self) -> Method {
        self.triangulation.method
    }

    pub fn joints(&self) -> &[String] {
        self.joints.as_deref().unwrap_or(&[])
    }

    pub fn units(&self) -> &str {
        &self.units
    }

    pub fn input(&self) -> Option<InputKind> {
        self.input
    }

    /// The session's state, with `expires_in_s` of idleness left.
    pub fn info(&self, expires_in_s: f64) -> SessionInfo {
        SessionInfo {
            id: self.id.clone(),
            expires_in_s,
            method: self.method(),
            lag: self.lag,
            history: self.history,
            next_index: self.ring.next_index(),
            pending: (self.ring.next_index() - self.unanswered) as usize,
            buffered: self.ring.len(),
            max_buffered: self.ring.capacity(),
            input: self.input.map(|k| k.name().to_string()),
        }
    }

    /// Appends 2D keypoint frames (as `/v1/triangulate` frames) and answers the
    /// frames that became final. On any error nothing of the append is kept.
    pub async fn append_keypoints(
        &mut self,
        pipeline: &Pipeline,
        frames: Vec<FrameInput>,
        at: AppendAt,
    ) -> Result<Answer, SessionError> {
        self.check_append(InputKind::Keypoints, frames.len(), at)?;
        let Some(joints) = self.joints.clone() else {
            return Err(SessionError::invalid(
                "joints",
                "keypoint frames need the session's `joints`, given when it is created",
            ));
        };
        let request = TriangulateRequest {
            cameras: None,
            rig: None,
            joints,
            frames,
            options: self.triangulation.clone(),
        };
        let frames = if request.frames.is_empty() {
            Vec::new()
        } else {
            let shape = match request.has_persons() {
                true => Shape::Persons,
                false => Shape::OnePerson,
            };
            self.check_shape(shape)?;
            let frames = match shape {
                Shape::Persons => validate_persons(self.specs.clone(), &request)?.frames,
                Shape::OnePerson => one_per_camera(validate(self.specs.clone(), &request)?.frames),
            };
            self.noise_unstated.get_or_insert(noise_unstated(&request));
            self.shape.get_or_insert(shape);
            frames
        };
        self.input.get_or_insert(InputKind::Keypoints);
        self.append_and_answer(
            pipeline,
            frames,
            at.flush,
            StageTimes::default(),
            Vec::new(),
        )
        .await
    }

    /// Appends image frames (as `/v1/poses` frames, images gathered) and answers
    /// the frames that became final; the 2D crops follow on from the last append.
    pub async fn append_images(
        &mut self,
        pipeline: &Pipeline,
        frames: ImageFrames,
        at: AppendAt,
    ) -> Result<Answer, SessionError> {
        self.check_append(InputKind::Images, frames.len(), at)?;
        if frames.is_empty() {
            return self
                .append_and_answer(
                    pipeline,
                    Vec::new(),
                    at.flush,
                    StageTimes::default(),
                    Vec::new(),
                )
                .await;
        }
        let input = PosesInput {
            cameras: self.specs.clone(),
            joints: self.joints.clone(),
            frames,
            options: self.options.poses.clone(),
        };
        if self.shape == Some(Shape::Persons) {
            return self.append_image_persons(pipeline, input, at).await;
        }
        let mut rois = self.rois.clone();
        let live = pipeline.estimate_live_2d(input, &mut rois).await?;
        self.check_joints(&live.joints)?;
        let before = self.image_state();
        self.set_image_state(live.joints, live.image_density, Shape::OnePerson);
        let frames = one_per_camera(live.frames);
        let answer = self
            .append_and_answer(pipeline, frames, at.flush, live.stages, live.warnings)
            .await;
        match answer.is_ok() {
            true => self.rois = rois,
            false => self.restore_image_state(before),
        }
        answer
    }

    /// What the first image append decides, as it was before an append.
    fn image_state(&self) -> ImageState {
        ImageState {
            joints: self.joints.clone(),
            image_density: self.image_density.clone(),
            noise_unstated: self.noise_unstated,
            input: self.input,
            shape: self.shape,
        }
    }

    /// The image path's joints, density and shape, set before the append's solve
    /// (which needs them) and restored if it fails.
    fn set_image_state(
        &mut self,
        joints: Vec<String>,
        density: Option<ResidualModel>,
        shape: Shape,
    ) {
        self.joints.get_or_insert(joints);
        self.image_density = density;
        self.noise_unstated = Some(false);
        self.input = Some(InputKind::Images);
        self.shape = Some(shape);
    }

    fn restore_image_state(&mut self, state: ImageState) {
        self.joints = state.joints;
        self.image_density = state.image_density;
        self.noise_unstated = state.noise_unstated;
        self.input = state.input;
        self.shape = state.shape;
    }

    /// The images of a multi-person session: every person of every view, the
    /// crops of the people followed carried across appends.
    async fn append_image_persons(
        &mut self,
        pipeline: &Pipeline,
        input: PosesInput,
        at: AppendAt,
    ) -> Result<Answer, SessionError> {
        let mut tracked = self.tracked.clone();
        let live = pipeline
            .estimate_live_2d_persons(input, &mut tracked)
            .await?;
        self.check_joints(&live.joints)?;
        let before = self.image_state();
        self.set_image_state(live.joints, None, Shape::Persons);
        let answer = self
            .append_and_answer(pipeline, live.frames, at.flush, live.stages, live.warnings)
            .await;
        match answer.is_ok() {
            true => self.tracked = tracked,
            false => self.restore_image_state(before),
        }
        answer
    }

    fn check_joints(&self, joints: &[String]) -> Result<(), SessionError> {
        match &self.joints {
            Some(mine) if mine != joints => Err(SessionError::Pipeline(PipelineError::internal(
                "the 2D stage answered other joints than the session's",
            ))),
            _ => Ok(()),
        }
    }

    /// Frames of one person per view after frames of several (or the reverse) are refused.
    fn check_shape(&self, shape: Shape) -> Result<(), SessionError> {
        match self.shape {
            Some(mine) if mine != shape => Err(SessionError::invalid(
                "frames",
                match mine {
                    Shape::Persons => "this session follows every person: its views give `persons`",
                    Shape::OnePerson => {
                        "this session follows one person: its views give `keypoints`"
                    }
                },
            )),
            _ => Ok(()),
        }
    }

    /// The checks every append makes before any work: the input kind, the
    /// frame count, and the index the frames start at.
    fn check_append(
        &self,
        kind: InputKind,
        frames: usize,
        at: AppendAt,
    ) -> Result<(), SessionError> {
        if let Some(input) = self.input.filter(|&k| k != kind) {
            return Err(SessionError::invalid(
                "frames",
                format!(
                    "this session takes {} frames (its first frames were); these are {}",
                    input.name(),
                    kind.name()
                ),
            ));
        }
        if frames > MAX_APPEND_FRAMES {
            return Err(SessionError::TooManyFrames { frames });
        }
        let expected = self.ring.next_index();
        match at.first_index {
            Some(first) if first < expected => Err(SessionError::Repeated {
                first,
                end: expected.min(first + frames as u64),
                expected,
            }),
            Some(first) if first > expected => Err(SessionError::Skipped { first, expected }),
            _ => Ok(()),
        }
    }

    /// Pushes the frames, solves what became final, and answers it; undoes the
    /// push when the solve fails.
    async fn append_and_answer(
        &mut self,
        pipeline: &Pipeline,
        frames: Vec<Vec<Vec<ViewKeypoints>>>,
        flush: bool,
        mut stages: StageTimes,
        mut warnings: Vec<String>,
    ) -> Result<Answer, SessionError> {
        let before = self.ring.next_index();
        for frame in frames {
            if self.ring.push(frame).is_err() {
                self.ring.truncate_to(before);
                return Err(SessionError::TooManyFrames {
                    frames: self.ring.capacity(),
                });
            }
        }
        let bytes = self.buffered_bytes();
        if bytes > MAX_SESSION_BYTES {
            self.ring.truncate_to(before);
            return Err(SessionError::TooLarge { bytes });
        }
        if self.shape == Some(Shape::Persons) && !self.history_given {
            self.history = self.history.max(PERSON_HISTORY_FRAMES);
        }
        let Some(span) = solve_span(
            self.ring.next_index(),
            self.unanswered,
            self.ring.start(),
            self.lag,
            self.history,
            flush,
        ) else {
            return Ok(Answer {
                stages,
                warnings,
                ..Answer::default()
            });
        };
        let solved = match self.shape {
            Some(Shape::Persons) => self.solve_persons(pipeline, &span).await,
            _ => self.solve(pipeline, &span).await,
        };
        let mut answer = match solved {
            Ok(answer) => answer,
            Err(e) => {
                self.ring.truncate_to(before);
                return Err(e.into());
            }
        };
        self.unanswered = span.answer.end;
        let keep_from = self.unanswered.saturating_sub(self.history as u64);
        self.ring.drop_before(keep_from);
        self.identities.forget_before(keep_from);
        stages.extend(std::mem::take(&mut answer.stages));
        warnings.append(&mut answer.warnings);
        Ok(Answer {
            warnings,
            stages,
            ..answer
        })
    }

    /// The joints a solve is of (known before any frame is pushed).
    fn solve_joints(&self) -> Result<Vec<String>, PipelineError> {
        self.joints
            .clone()
            .ok_or_else(|| PipelineError::internal("a session solve before its joints are known"))
    }

    /// The one-person solve of `span`, its final frames answered.
    async fn solve(&self, pipeline: &Pipeline, span: &SolveSpan) -> Result<Answer, PipelineError> {
        let joints = self.solve_joints()?;
        let frames = self
            .ring
            .range(span.solve.clone())
            .map(|frame| {
                let view = |persons: &Vec<ViewKeypoints>| {
                    persons
                        .first()
                        .cloned()
                        .unwrap_or_else(|| missing_view(joints.len()))
                };
                frame.iter().map(view).collect()
            })
            .collect();
        let clip = Clip {
            cameras: self.cameras.clone(),
            units: self.units.clone(),
            frames,
            joints,
            solver: solver_3d(self.triangulation.solver),
            image_density: self.image_density.clone(),
            noise_unstated: self.noise_unstated.unwrap_or(false),
        };
        let (_, solved) = pipeline
            .solve_take_clip_checked(clip, &self.triangulation, RigCheck::Skip)
            .await?;
        let skip = (span.answer.start - span.solve.start) as usize;
        Ok(Answer {
            frames: solved
                .frames
                .into_iter()
                .skip(skip)
                .zip(span.answer.clone())
                .map(|(frame, index)| SessionFrameOutput { index, frame })
                .collect(),
            persons: Vec::new(),
            temporal_prior: solved.temporal_prior,
            placement_sd: solved.placement_sd,
            warnings: solved.warnings,
            stages: solved.stages,
        })
    }

    /// The multi-person solve of `span`: association and tracking over its
    /// frames, the window's ids mapped to the session's through the frames
    /// already answered, its final frames answered and remembered.
    async fn solve_persons(
        &mut self,
        pipeline: &Pipeline,
        span: &SolveSpan,
    ) -> Result<Answer, PipelineError> {
        let mut clip = PersonsClip::new(
            self.cameras.clone(),
            self.units.clone(),
            self.solve_joints()?,
            self.ring.range(span.solve.clone()).cloned().collect(),
            solver_3d(self.triangulation.solver),
        )
        .with_noise_unstated(self.noise_unstated.unwrap_or(false))
        .for_take()
        .without_rig_check();
        if self.options.poses.has_persons() {
            clip = clip.with_mirror_check();
        }
        clip.check_association_pairs()?;
        let (_, solved) = pipeline.solve_persons(clip, &self.triangulation).await?;
        let mapping = self.identities.map_window(span.solve.start, &solved.frames);
        let skip = (span.answer.start - span.solve.start) as usize;
        let mut persons = Vec::new();
        for (mut frame, index) in solved
            .frames
            .into_iter()
            .skip(skip)
            .zip(span.answer.clone())
        {
            for person in &mut frame.persons {
                person.id = mapping.get(&person.id).copied().unwrap_or(person.id);
            }
            frame.persons.sort_by_key(|p| p.id);
            self.identities.record(index, &frame);
            persons.push(SessionPersonsFrameOutput { index, frame });
        }
        Ok(Answer {
            frames: Vec::new(),
            persons,
            temporal_prior: None,
            placement_sd: solved.tracks.iter().find_map(|t| t.placement_sd),
            warnings: solved.warnings,
            stages: solved.stages,
        })
    }

    /// Bytes of 2D the session holds now.
    pub fn buffered_bytes(&self) -> usize {
        let keypoints: usize = self
            .ring
            .range(self.ring.start()..self.ring.next_index())
            .flatten()
            .flatten()
            .map(|view| view.keypoints.len())
            .sum();
        keypoints * BYTES_PER_KEYPOINT
    }

    /// Whether the session follows every person in view (known from its
    /// options or its first frames).
    pub fn shape(&self) -> Option<Shape> {
        self.shape
    }
}

/// The session state an image append sets before its solve.
struct ImageState {
    joints: Option<Vec<String>>,
    image_density: Option<ResidualModel>,
    noise_unstated: Option<bool>,
    input: Option<InputKind>,
    shape: Option<Shape>,
}

/// One-person frames as the ring holds every frame: one person per camera.
fn one_per_camera(frames: Vec<Vec<ViewKeypoints>>) -> Vec<Vec<Vec<ViewKeypoints>>> {
    frames
        .into_iter()
        .map(|views| views.into_iter().map(|view| vec![view]).collect())
        .collect()
}

/// `value` when it is at most `max`, else the field's error.
fn bounded(value: usize, max: usize, field: &str) -> Result<usize, SessionError> {
    if value <= max {
        Ok(value)
    } else {
        Err(SessionError::invalid(
            field,
            format!("{value}: at most {max} frames"),
        ))
    }
}

/// The past each solve sees again by default: a temporal prior's overlap, the
/// compiler's window less one for `upose3d`, nothing for per-frame methods.
fn default_history(options: &TriangulateOptions, compiler_window: Option<usize>) -> usize {
    if options.asks_trajectories() {
        TAKE_WINDOW_OVERLAP
    } else if options.method == Method::Upose3d {
        compiler_window.map_or(0, |w| w.saturating_sub(1))
    } else {
        0
    }
}

/// The image frames of an append: per frame, each view's camera, image and optional box.
pub type ImageFrames = Vec<Vec<ViewImageInput>>;
