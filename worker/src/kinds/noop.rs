//! `noop`: one stage that does nothing. For smoke tests of a deployment and for the queue
//! benchmarks (what the queue itself costs per job).

use crate::{JobFailure, JobKind, StageContext};
use bytes::Bytes;
use flyscan_store::Job;

/// The `noop` kind.
#[derive(Debug, Clone, Copy)]
pub struct Noop;

#[async_trait::async_trait]
impl JobKind for Noop {
    fn name(&self) -> &'static str {
        "noop"
    }

    fn stages(&self, _job: &Job) -> Result<Vec<String>, JobFailure> {
        Ok(vec!["run".into()])
    }

    async fn run_stage(&self, _stage: &str, _ctx: &StageContext) -> Result<Bytes, JobFailure> {
        Ok(Bytes::new())
    }
}
