//! flyscan-api: the wire between the flyscan service and its clients. Owns the request and
//! response types (serde + utoipa schemas), the base of the OpenAPI document (the server adds
//! its routes to it), the tus vocabulary, and, with the `client` feature, a typed async HTTP
//! client that the CLI and the tests use.

pub mod params;
pub mod range;
pub mod tus;
pub mod types;

#[cfg(feature = "client")]
pub mod client;
#[cfg(feature = "client")]
pub mod sse;

pub use params::*;
pub use types::*;

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};

/// The media type of error bodies (RFC 9457).
pub const PROBLEM_JSON: &str = "application/problem+json";
/// The header that makes `POST /v1/jobs` safe to repeat.
pub const IDEMPOTENCY_KEY: &str = "idempotency-key";
/// The header carrying the request id (echoed in responses and problem documents).
pub const REQUEST_ID: &str = "x-request-id";

/// The base OpenAPI document: metadata, the bearer security scheme, and every schema. The
/// server merges the paths of its routers into it.
#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "flyscan",
        description = "Rectifies motion-distorted aerial laser scans: upload captures, run jobs, download results."
    ),
    modifiers(&BearerAuth),
    security(("bearer" = [])),
    components(schemas(
        Role, Problem, ProblemLimit, ItemProblem, Project, Me, SignInCode, SignInToken, ProjectCreate, ProjectCreated, ProjectList,
        TokenInfo, TokenCreate, TokenCreated, TokenList, UploadInfo, CaptureKind, CaptureState,
        CaptureFileRef, CaptureCreate, CaptureFile, Capture, CaptureList, JobState,
        StageProgress, JobError, Job, JobCreate, JobList, LogLine, JobLog, Artifact, ArtifactList, Health,
        RectifyParams, CalibrateParams, AlignRoute, AlignSettings, AlignParams, EvaluateParams, SurveyParams
    )),
    tags(
        (name = "projects", description = "Projects: every resource belongs to one"),
        (name = "tokens", description = "API tokens of the caller's project"),
        (name = "uploads", description = "Resumable uploads (tus 1.0)"),
        (name = "captures", description = "Sets of uploaded files forming one capture"),
        (name = "jobs", description = "Processing jobs and their progress"),
        (name = "artifacts", description = "Outputs of jobs"),
        (name = "ops", description = "Health, readiness, metrics, this document")
    )
)]
pub struct ApiDoc;

/// Adds the `bearer` HTTP security scheme every `/v1` route uses.
struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}
