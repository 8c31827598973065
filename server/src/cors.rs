//! CORS, so browser clients on other origins (Uppy, tus-js-client, the dashboard served
//! elsewhere) can upload and read: preflights are answered here, and every answer to an
//! allowed origin names the headers a tus client must read. Written here rather than with
//! tower-http's layer because that layer answers *every* OPTIONS request as a preflight,
//! which would swallow the tus discovery request (`OPTIONS /v1/uploads`, answered with
//! `Tus-Version` and friends).
//!
//! Also the tus core's `X-HTTP-Method-Override`: a `POST` carrying it is handled as the
//! method it names, for clients behind proxies that drop `PATCH` and `DELETE`.

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::state::AppState;

/// Request headers a browser may send.
const ALLOW_HEADERS: &str = "authorization, content-type, idempotency-key, if-none-match, \
    if-range, range, last-event-id, x-request-id, x-http-method-override, tus-resumable, \
    upload-length, upload-offset, upload-metadata, upload-checksum, upload-defer-length, \
    upload-concat";
/// Response headers a browser script may read (tus needs Location and the Upload-* ones).
const EXPOSE_HEADERS: &str = "location, etag, content-range, accept-ranges, x-request-id, \
    retry-after, tus-resumable, tus-version, tus-extension, tus-max-size, \
    tus-checksum-algorithm, upload-offset, upload-length, upload-metadata, upload-expires";
const ALLOW_METHODS: &str = "GET, HEAD, POST, PATCH, DELETE, OPTIONS";

/// The value of `Access-Control-Allow-Origin` for `origin`, if it is allowed.
fn allowed(origins: &[String], origin: &HeaderValue) -> Option<HeaderValue> {
    if origins.iter().any(|o| o == "*") {
        return Some(HeaderValue::from_static("*"));
    }
    let text = origin.to_str().ok()?;
    origins
        .iter()
        .any(|o| o.eq_ignore_ascii_case(text))
        .then(|| origin.clone())
}

fn is_preflight(request: &Request) -> bool {
    request.method() == Method::OPTIONS
        && request.headers().contains_key(header::ORIGIN)
        && request
            .headers()
            .contains_key(header::ACCESS_CONTROL_REQUEST_METHOD)
}

fn stamp(headers: &mut HeaderMap, allow: HeaderValue) {
    headers.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, allow);
    headers.append(header::VARY, HeaderValue::from_static("origin"));
}

/// The CORS middleware (outermost, so error answers carry the headers too).
pub async fn cors(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let origins = &state.limits.cors_origins;
    let allow = request
        .headers()
        .get(header::ORIGIN)
        .and_then(|origin| allowed(origins, origin));
    if is_preflight(&request) {
        let mut response = StatusCode::NO_CONTENT.into_response();
        if let Some(allow) = allow {
            let headers = response.headers_mut();
            stamp(headers, allow);
            headers.insert(
                header::ACCESS_CONTROL_ALLOW_METHODS,
                HeaderValue::from_static(ALLOW_METHODS),
            );
            headers.insert(
                header::ACCESS_CONTROL_ALLOW_HEADERS,
                HeaderValue::from_static(ALLOW_HEADERS),
            );
            headers.insert(
                header::ACCESS_CONTROL_MAX_AGE,
                HeaderValue::from_static("86400"),
            );
        }
        return response;
    }
    let mut response = next.run(request).await;
    if let Some(allow) = allow {
        let headers = response.headers_mut();
        stamp(headers, allow);
        headers.insert(
            header::ACCESS_CONTROL_EXPOSE_HEADERS,
            HeaderValue::from_static(EXPOSE_HEADERS),
        );
    }
    response
}

/// Applies `X-HTTP-Method-Override` of a `POST` (tus core). Must run before routing.
pub fn method_override(mut request: Request<Body>) -> Request<Body> {
    if request.method() != Method::POST {
        return request;
    }
    let named = request
        .headers()
        .get("x-http-method-override")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| match v.trim().to_ascii_uppercase().as_str() {
            "PATCH" => Some(Method::PATCH),
            "DELETE" => Some(Method::DELETE),
            "HEAD" => Some(Method::HEAD),
            "GET" => Some(Method::GET),
            _ => None,
        });
    if let Some(method) = named {
        *request.method_mut() = method;
    }
    request
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn origins_are_matched_or_wildcarded() {
        let a = HeaderValue::from_static("https://a.example");
        assert_eq!(allowed(&["*".into()], &a).unwrap(), "*");
        let list = ["https://a.example".to_string()];
        assert_eq!(allowed(&list, &a).unwrap(), "https://a.example");
        assert!(allowed(&list, &HeaderValue::from_static("https://b.example")).is_none());
        assert!(allowed(&[], &a).is_none());
    }

    #[test]
    fn only_a_post_is_overridden() {
        let request = |method: Method, header: &str| {
            axum::http::Request::builder()
                .method(method)
                .header("x-http-method-override", header)
                .body(Body::empty())
                .unwrap()
        };
        assert_eq!(
            method_override(request(Method::POST, "patch")).method(),
            Method::PATCH
        );
        assert_eq!(
            method_override(request(Method::POST, "PUT")).method(),
            Method::POST
        );
        assert_eq!(
            method_override(request(Method::GET, "DELETE")).method(),
            Method::GET
        );
    }
}
