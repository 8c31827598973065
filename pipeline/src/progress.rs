//! Progress reports that can stop a long step. A step reports its fraction done to a sink the
//! caller gives; the sink answers whether to go on ([`Flow`]). At its next check point the step
//! returns [`Error::Cancelled`] instead of a result, so a caller (the worker, on a job's cancel)
//! gets its thread back within one check interval rather than at the end of the step. The
//! library stays synchronous: nothing here waits or polls.

use crate::error::{Error, Result};
use std::ops::ControlFlow;

/// A sink's answer: go on, or stop at the next check point.
pub type Flow = ControlFlow<()>;

/// The answer of a sink that never stops the step.
pub const GO_ON: Flow = ControlFlow::Continue(());

/// The answer of a sink that wants the step to stop.
pub const STOP: Flow = ControlFlow::Break(());

/// A check point: `Err(Error::Cancelled)` when the sink asked to stop.
pub fn check(flow: Flow) -> Result<()> {
    match flow {
        ControlFlow::Continue(()) => Ok(()),
        ControlFlow::Break(()) => Err(Error::Cancelled),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stop_is_the_cancelled_error_and_going_on_is_not() {
        assert!(check(GO_ON).is_ok());
        assert!(matches!(check(STOP), Err(Error::Cancelled)));
    }
}
