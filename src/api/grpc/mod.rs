//! The gRPC service of `proto/upose3d.proto` (`upose3d serve --grpc-port`): the
//! same calls as the HTTP routes, answered by the same transport-neutral
//! functions (`triangulate::answer`, `poses::answer`, `sessions::{open, info,
//! close, append}`), with the same API keys (`authorization: Bearer` metadata),
//! concurrency permits, time limit, body limit and metrics; one bidirectional
//! stream per session with back-pressure; and `grpc.health.v1`.

pub mod convert;

/// The messages and the service generated from `proto/upose3d.proto` at build time.
#[allow(clippy::all, missing_docs)]
pub mod pb {
    tonic::include_proto!("upose3d.v1");
}

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::http::StatusCode;
use prost::Message;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataMap;
use tonic::{Code, Request, Response, Status, Streaming};

use super::error::{ApiError, ErrorBody, ErrorDetail};
use super::poses::PosesAnswer;
use super::sessions::{AppendBody, SessionAnswer};
use super::triangulate::TriangulateAnswer;
use super::{auth, poses, sessions, triangulate, AppState};
use pb::upose3d_server::{Upose3d, Upose3dServer};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_server::{Health, HealthServer};
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};

/// The service's full name (also a `grpc.health.v1` service name).
pub const SERVICE_NAME: &str = "upose3d.v1.Upose3d";

/// Answers a session stream holds for a client that is slow to read; past them
/// the server stops reading the client's messages (HTTP/2 flow control then
/// stops the client), so a client that never reads costs bounded memory.
pub const STREAM_ANSWERS_BUFFERED: usize = 4;

/// How often the health service looks whether the models became ready.
const READINESS_POLL: Duration = Duration::from_millis(100);

/// The metrics route label of a gRPC method (its HTTP/2 path).
fn route(method: &str) -> String {
    format!("/{SERVICE_NAME}/{method}")
}

/// The service: the shared state every HTTP handler has too.
pub struct GrpcService {
    state: Arc<AppState>,
}

/// The gRPC server of `state`, with its message size limits set from the HTTP body limit.
pub fn service(state: Arc<AppState>) -> Upose3dServer<GrpcService> {
    let limit = state.limits.max_body_bytes;
    Upose3dServer::new(GrpcService { state })
        .max_decoding_message_size(limit)
        .max_encoding_message_size(usize::MAX)
}

/// The gRPC status of an API error: the code by its HTTP status, the JSON
/// error body (code, message, field) as the status details.
pub fn status(error: &ApiError) -> Status {
    let code = match error.status {
        StatusCode::BAD_REQUEST | StatusCode::UNPROCESSABLE_ENTITY => Code::InvalidArgument,
        StatusCode::UNAUTHORIZED => Code::Unauthenticated,
        StatusCode::FORBIDDEN => Code::PermissionDenied,
        StatusCode::NOT_FOUND => Code::NotFound,
        // Another replica owns the session: the client goes there (the message names it).
        StatusCode::MISDIRECTED_REQUEST => Code::FailedPrecondition,
        StatusCode::CONFLICT => Code::FailedPrecondition,
        StatusCode::PAYLOAD_TOO_LARGE | StatusCode::TOO_MANY_REQUESTS => Code::ResourceExhausted,
        StatusCode::REQUEST_TIMEOUT | StatusCode::GATEWAY_TIMEOUT => Code::DeadlineExceeded,
        StatusCode::SERVICE_UNAVAILABLE => Code::Unavailable,
        _ => Code::Internal,
    };
    let details = pb::ErrorBody {
        error: Some(pb::ErrorDetail {
            code: error.code.to_string(),
            message: error.message.clone(),
            field: error.field.clone(),
        }),
    };
    Status::with_details(code, error.message.clone(), details.encode_to_vec().into())
}

/// The error body a gRPC status carries in its details (clients: see [`status`]).
pub fn error_body(status: &Status) -> Option<ErrorBody> {
    let body = pb::ErrorBody::decode(status.details()).ok()?;
    let detail = body.error?;
    Some(ErrorBody {
        error: ErrorDetail {
            code: detail.code,
            message: detail.message,
            field: detail.field,
        },
    })
}

/// Lets a call through only with `authorization: Bearer <key>` of a known key
/// (no keys configured: every call).
fn authorize(state: &AppState, metadata: &MetadataMap) -> Result<(), ApiError> {
    let authorization = metadata.get("authorization").and_then(|v| v.to_str().ok());
    match auth::bearer_refusal(state.api_keys(), authorization) {
        None => Ok(()),
        Some(reason) => Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            reason,
        )),
    }
}

/// Runs `work` under the HTTP routes' policies: a concurrency permit (none
/// free: overloaded at once) and the request time limit.
async fn limited<T>(
    state: &AppState,
    work: impl Future<Output = Result<T, ApiError>>,
) -> Result<T, ApiError> {
    let _permit = state
        .try_permit()
        .ok_or_else(|| ApiError::overloaded(state.limits.max_concurrent))?;
    let limit = state.limits.request_timeout;
    tokio::time::timeout(limit, work)
        .await
        .map_err(|_| ApiError::timeout(limit.as_secs_f64()))?
}

/// Records one call (or one stream message) as the HTTP layer records a request.
fn record<T>(state: &AppState, method: &str, result: &Result<T, ApiError>, started: Instant) {
    let status = match result {
        Ok(_) => StatusCode::OK.as_u16(),
        Err(error) => {
            state.telemetry.metrics.count_error(error.code);
            error.status.as_u16()
        }
    };
    state
        .telemetry
        .record_request(&route(method), status, started.elapsed());
}

impl GrpcService {
    /// One unary call: authorized, limited, recorded.
    async fn unary<T>(
        &self,
        method: &'static str,
        metadata: &MetadataMap,
        work: impl Future<Output = Result<T, ApiError>>,
    ) -> Result<Response<T>, Status> {
        let started = Instant::now();
        let result = {
            let _in_flight = self.state.telemetry.metrics.track_in_flight();
            match authorize(&self.state, metadata) {
                Ok(()) => limited(&self.state, work).await,
                Err(e) => Err(e),
            }
        };
        record(&self.state, method, &result, started);
        result.map(Response::new).map_err(|e| status(&e))
    }
}

fn triangulate_reply(answer: TriangulateAnswer) -> pb::TriangulateReply {
    use pb::triangulate_reply::Result as Reply;
    pb::TriangulateReply {
        result: Some(match answer {
            TriangulateAnswer::Single(r) => Reply::Single(convert::triangulate_response(r)),
            TriangulateAnswer::Persons(r) => Reply::Persons(convert::persons_response(r)),
        }),
    }
}

fn poses_reply(answer: PosesAnswer) -> pb::PosesReply {
    use pb::poses_reply::Result as Reply;
    pb::PosesReply {
        result: Some(match answer {
            PosesAnswer::Single(r) => Reply::Single(convert::poses_response(r)),
            PosesAnswer::Persons(r) => Reply::Persons(convert::poses_persons_response(r)),
        }),
    }
}

fn session_reply(answer: SessionAnswer) -> pb::SessionFramesReply {
    use pb::session_frames_reply::Result as Reply;
    pb::SessionFramesReply {
        result: Some(match answer {
            SessionAnswer::Single(r) => Reply::Single(convert::session_frames_response(r)),
            SessionAnswer::Persons(r) => Reply::Persons(convert::session_persons_response(r)),
        }),
    }
}

/// The append body of a message (its frames are required).
fn append_body(frames: Option<pb::session_append::Frames>) -> Result<AppendBody, ApiError> {
    match frames {
        Some(pb::session_append::Frames::Keypoints(request)) => Ok(AppendBody::Keypoints(
            convert::typed(convert::keypoint_append(&request))?,
        )),
        Some(pb::session_append::Frames::Images(request)) => {
            let (body, parts) = convert::image_append(request)?;
            Ok(AppendBody::Images(convert::typed(body)?, Some(parts)))
        }
        None => Err(ApiError::invalid(
            "frames",
            "an append carries `keypoints` or `images` frames",
        )),
    }
}

/// Appends one stream message to the stream's session: the first message names
/// it, later ones name the same session or none.
async fn stream_append(
    state: &AppState,
    bound: &mut Option<String>,
    message: pb::SessionAppend,
) -> Result<SessionAnswer, ApiError> {
    let id = match (bound.as_ref(), message.id.is_empty()) {
        (None, true) => {
            return Err(ApiError::invalid(
                "id",
                "the first message of a stream names its session (`id`)",
            ))
        }
        (None, false) => bound.insert(message.id).clone(),
        (Some(id), true) => id.clone(),
        (Some(id), false) if *id == message.id => id.clone(),
        (Some(id), false) => {
            return Err(ApiError::invalid(
                "id",
                format!(
                    "this stream is session `{id}`'s; open another stream for `{}`",
                    message.id
                ),
            ))
        }
    };
    let body = append_body(message.frames)?;
    limited(state, sessions::append(state, &id, body)).await
}

/// Reads a session stream's messages one at a time and answers each before the
/// next is read; ends after the first error (the session itself keeps every
/// frame appended before it: a failed append keeps nothing, and a message the
/// client stopped sending halfway was never appended).
async fn run_stream(
    state: Arc<AppState>,
    mut inbound: Streaming<pb::SessionAppend>,
    answers: mpsc::Sender<Result<pb::SessionFramesReply, Status>>,
) {
    let mut bound = None;
    loop {
        let message = match inbound.message().await {
            Ok(Some(message)) => message,
            Ok(None) => return,
            Err(error) => {
                // E.g. a message cut off mid-way: never appended; the client
                // (if it still reads) learns why the stream ended.
                tracing::info!(code = ?error.code(), message = error.message(), session = ?bound, "a session stream broke off");
                let _ = answers.send(Err(error)).await;
                return;
            }
        };
        let started = Instant::now();
        let result = {
            let _in_flight = state.telemetry.metrics.track_in_flight();
            stream_append(&state, &mut bound, message).await
        };
        record(&state, "StreamSession", &result, started);
        let failed = result.is_err();
        let reply = result.map(session_reply).map_err(|e| status(&e));
        if answers.send(reply).await.is_err() || failed {
            return;
        }
    }
}

#[tonic::async_trait]
impl Upose3d for GrpcService {
    async fn triangulate(
        &self,
        request: Request<pb::TriangulateRequest>,
    ) -> Result<Response<pb::TriangulateReply>, Status> {
        let (metadata, _, request) = request.into_parts();
        self.unary("Triangulate", &metadata, async {
            let request = convert::typed(convert::triangulate_request(&request)?)?;
            triangulate::answer(&self.state, request)
                .await
                .map(triangulate_reply)
        })
        .await
    }

    async fn poses(
        &self,
        request: Request<pb::PosesRequest>,
    ) -> Result<Response<pb::PosesReply>, Status> {
        let (metadata, _, request) = request.into_parts();
        self.unary("Poses", &metadata, async {
            let (body, parts) = convert::poses_request(request)?;
            poses::answer(&self.state, convert::typed(body)?, Some(parts))
                .await
                .map(poses_reply)
        })
        .await
    }

    async fn create_session(
        &self,
        request: Request<pb::SessionRequest>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        let (metadata, _, request) = request.into_parts();
        self.unary("CreateSession", &metadata, async {
            let request = convert::typed(convert::session_request(&request)?)?;
            sessions::open(&self.state, request)
                .await
                .map(convert::session_info)
        })
        .await
    }

    async fn get_session(
        &self,
        request: Request<pb::SessionId>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        let (metadata, _, request) = request.into_parts();
        self.unary("GetSession", &metadata, async {
            sessions::info(&self.state, &request.id)
                .await
                .map(convert::session_info)
        })
        .await
    }

    async fn delete_session(
        &self,
        request: Request<pb::SessionId>,
    ) -> Result<Response<pb::SessionDeleted>, Status> {
        let (metadata, _, request) = request.into_parts();
        self.unary("DeleteSession", &metadata, async {
            sessions::close(&self.state, &request.id)?;
            Ok(pb::SessionDeleted { id: request.id })
        })
        .await
    }

    async fn append_frames(
        &self,
        request: Request<pb::SessionAppend>,
    ) -> Result<Response<pb::SessionFramesReply>, Status> {
        let (metadata, _, request) = request.into_parts();
        self.unary("AppendFrames", &metadata, async {
            let body = append_body(request.frames)?;
            sessions::append(&self.state, &request.id, body)
                .await
                .map(session_reply)
        })
        .await
    }

    type StreamSessionStream = ReceiverStream<Result<pb::SessionFramesReply, Status>>;

    async fn stream_session(
        &self,
        request: Request<Streaming<pb::SessionAppend>>,
    ) -> Result<Response<Self::StreamSessionStream>, Status> {
        if let Err(error) = authorize(&self.state, request.metadata()) {
            let refused = status(&error);
            record(
                &self.state,
                "StreamSession",
                &Err::<(), _>(error),
                Instant::now(),
            );
            return Err(refused);
        }
        let (answers, receiver) = mpsc::channel(STREAM_ANSWERS_BUFFERED);
        tokio::spawn(run_stream(
            Arc::clone(&self.state),
            request.into_inner(),
            answers,
        ));
        Ok(Response::new(ReceiverStream::new(receiver)))
    }
}

/// `grpc.health.v1`: `""` and [`SERVICE_NAME`] are SERVING while `/health/ready`
/// would answer 200 (every model loaded and warmed up, the rig store reachable),
/// NOT_SERVING otherwise; other names NOT_FOUND.
pub struct HealthService {
    state: Arc<AppState>,
}

/// The health service of `state`.
pub fn health_service(state: Arc<AppState>) -> HealthServer<HealthService> {
    HealthServer::new(HealthService { state })
}

impl HealthService {
    async fn status(&self, service: &str) -> Result<ServingStatus, Status> {
        if !(service.is_empty() || service == SERVICE_NAME) {
            return Err(Status::not_found(format!("no service `{service}` here")));
        }
        let ready = self.state.registry().is_some() && self.state.rigs.check_ready().await.is_ok();
        Ok(if ready {
            ServingStatus::Serving
        } else {
            ServingStatus::NotServing
        })
    }
}

fn health_answer(status: ServingStatus) -> HealthCheckResponse {
    HealthCheckResponse {
        status: status as i32,
    }
}

#[tonic::async_trait]
impl Health for HealthService {
    async fn check(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<HealthCheckResponse>, Status> {
        let status = self.status(&request.get_ref().service).await?;
        Ok(Response::new(health_answer(status)))
    }

    type WatchStream = ReceiverStream<Result<HealthCheckResponse, Status>>;

    /// The status now, then each change (at most one answer waits for the client).
    async fn watch(
        &self,
        request: Request<HealthCheckRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let service = request.into_inner().service;
        let mut last = self.status(&service).await?;
        let (answers, receiver) = mpsc::channel(1);
        let state = Arc::clone(&self.state);
        tokio::spawn(async move {
            let watched = HealthService { state };
            if answers.send(Ok(health_answer(last))).await.is_err() {
                return;
            }
            loop {
                tokio::time::sleep(READINESS_POLL).await;
                let Ok(now) = watched.status(&service).await else {
                    return;
                };
                if now != last && answers.send(Ok(health_answer(now))).await.is_err() {
                    return;
                }
                if answers.is_closed() {
                    return;
                }
                last = now;
            }
        });
        Ok(Response::new(ReceiverStream::new(receiver)))
    }
}

/// The interceptor that guards the health service with the API keys (`--auth-all`).
pub fn health_auth(
    state: Arc<AppState>,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |request: Request<()>| match authorize(&state, request.metadata()) {
        Ok(()) => Ok(request),
        Err(error) => Err(status(&error)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::SessionError;

    #[test]
    fn statuses_follow_the_http_status_and_carry_the_error_body() {
        let cases = [
            (ApiError::invalid("frames[0]", "bad"), Code::InvalidArgument),
            (ApiError::not_found("gone"), Code::NotFound),
            (ApiError::overloaded(4), Code::ResourceExhausted),
            (ApiError::payload_too_large("big"), Code::ResourceExhausted),
            (ApiError::not_ready("loading"), Code::Unavailable),
            (ApiError::timeout(1.0), Code::DeadlineExceeded),
            (ApiError::internal("bug"), Code::Internal),
            (
                SessionError::NotFound {
                    id: "x".into(),
                    idle_s: 1.0,
                }
                .into(),
                Code::NotFound,
            ),
        ];
        for (error, code) in cases {
            let status = status(&error);
            assert_eq!(status.code(), code, "{error}");
            let body = error_body(&status).expect("a body");
            assert_eq!(body.error.code, error.code);
            assert_eq!(body.error.field, error.field);
            assert_eq!(body.error.message, error.message);
        }
    }
}
