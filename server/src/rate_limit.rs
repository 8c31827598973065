//! Requests per token: a GCRA limiter (governor) keyed by token, checked when a request
//! authenticates, so that one client (a runaway script) cannot crowd out the others. Over the
//! limit, a 429 problem naming `requests_per_minute_per_token` with `Retry-After`. Per server
//! process: behind a load balancer each server allows the rate.

use std::num::NonZeroU32;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::http::StatusCode;
use flyscan_store::TokenId;
use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota};

use crate::error::ApiError;

/// The limiter of a server.
pub struct RateLimit {
    per_minute: NonZeroU32,
    limiter: DefaultKeyedRateLimiter<TokenId>,
    clock: DefaultClock,
    /// Checks so far, to forget idle tokens now and then.
    checks: AtomicU64,
}

/// Every this many checks, tokens whose budget is full again are forgotten.
const FORGET_EVERY: u64 = 4096;

impl std::fmt::Debug for RateLimit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RateLimit")
            .field("per_minute", &self.per_minute)
            .finish_non_exhaustive()
    }
}

impl RateLimit {
    /// `per_minute` requests per token and minute, a tenth of them (at least ten) at once.
    pub fn new(per_minute: NonZeroU32) -> Self {
        let burst = NonZeroU32::new((per_minute.get() / 10).max(10)).unwrap_or(NonZeroU32::MIN);
        RateLimit {
            per_minute,
            limiter: DefaultKeyedRateLimiter::keyed(
                Quota::per_minute(per_minute).allow_burst(burst),
            ),
            clock: DefaultClock::default(),
            checks: AtomicU64::new(0),
        }
    }

    /// Counts one request of `token`; a 429 (with how long to wait) when it is over.
    pub fn check(&self, token: TokenId) -> Result<(), ApiError> {
        if self.checks.fetch_add(1, Ordering::Relaxed) % FORGET_EVERY == FORGET_EVERY - 1 {
            self.forget_idle();
        }
        match self.limiter.check_key(&token) {
            Ok(()) => Ok(()),
            Err(not_until) => {
                let wait = not_until.wait_time_from(self.clock.now());
                Err(ApiError::over_limit_for(
                    StatusCode::TOO_MANY_REQUESTS,
                    "rate_limited",
                    "requests_per_minute_per_token",
                    u64::from(self.per_minute.get()),
                    wait,
                    format!(
                        "this token made more than {} requests a minute; wait {:.1} s",
                        self.per_minute,
                        wait.as_secs_f64()
                    ),
                ))
            }
        }
    }

    /// Forgets tokens whose budget is full again (bounded memory over many tokens).
    pub fn forget_idle(&self) {
        self.limiter.retain_recent();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_over_its_burst_waits_and_others_do_not() {
        let limit = RateLimit::new(NonZeroU32::new(60).unwrap_or(NonZeroU32::MIN));
        let (a, b) = (TokenId(uuid::Uuid::new_v4()), TokenId(uuid::Uuid::new_v4()));
        for _ in 0..10 {
            assert!(limit.check(a).is_ok());
        }
        let refused = limit.check(a).expect_err("over the burst");
        let problem = refused.problem();
        assert_eq!(problem.status, 429);
        assert_eq!(
            problem.limit.map(|l| (l.name, l.value)),
            Some(("requests_per_minute_per_token".to_string(), 60))
        );
        assert!(matches!(
            refused,
            ApiError::OverLimit {
                retry_after_s: Some(1),
                ..
            }
        ));
        assert!(limit.check(b).is_ok());
    }
}
