//! Job kinds for tests and benchmarks only (feature `testkit`): no production worker registers
//! them, and the server refuses their names.

use crate::{ClaimedJob, JobFailure, JobKind, StageContext};
use bytes::Bytes;

/// `noop`: one stage that does nothing, so a job costs what the queue costs.
#[derive(Debug, Clone, Copy, Default)]
pub struct Noop;

/// The name [`Noop`] registers under.
pub const NOOP: &str = "noop";

#[async_trait::async_trait]
impl JobKind for Noop {
    fn name(&self) -> &'static str {
        NOOP
    }
    fn stages(&self, _job: &ClaimedJob) -> Result<Vec<String>, JobFailure> {
        Ok(vec!["run".into()])
    }
    async fn run_stage(&self, _stage: &str, _ctx: &StageContext) -> Result<Bytes, JobFailure> {
        Ok(Bytes::new())
    }
}
