//! The dashboard: the files of `web/` (HTML, CSS, JavaScript modules, vendored libraries),
//! embedded in the binary at build time and served at `/` and `/web/…`. The page talks to the
//! public `/v1` API only, with the token it keeps in the tab's session storage; these routes
//! need no token (they hold no data). Every answer carries an ETag (revalidated with
//! `If-None-Match`), a cache policy (vendored libraries live in versioned folders and are
//! immutable; the rest is revalidated each time), `nosniff`, and a strict
//! Content-Security-Policy: scripts, styles and connections from this origin only, no inline
//! code, no frames, no plugins.

use std::collections::HashMap;
use std::sync::OnceLock;

use axum::Router;
use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use include_dir::{Dir, include_dir};
use sha2::Digest;

use crate::error::ApiError;

static ASSETS: Dir<'static> = include_dir!("$CARGO_MANIFEST_DIR/../web");

/// The policy of every page: nothing runs or loads that this origin did not serve (`blob:`
/// and `data:` images are the downloaded report pictures).
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; \
    style-src 'self'; img-src 'self' blob: data:; connect-src 'self'; font-src 'self'; \
    worker-src 'self' blob:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// Cache policy of files that change with the server's version.
const REVALIDATE: &str = "no-cache";
/// Cache policy of vendored libraries: their folder names carry their version.
const IMMUTABLE: &str = "public, max-age=31536000, immutable";

/// The dashboard's routes (outside the OpenAPI document: they are the page, not the API).
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route("/", get(index))
        .route("/index.html", get(index))
        .route("/web/{*path}", get(asset))
}

async fn index(headers: HeaderMap) -> Response {
    serve("index.html", &headers)
}

async fn asset(Path(path): Path<String>, headers: HeaderMap) -> Response {
    serve(&path, &headers)
}

/// One embedded file as a response, or a 404 problem document.
fn serve(path: &str, request: &HeaderMap) -> Response {
    let Some((bytes, etag)) = lookup(path) else {
        return ApiError::NotFound(format!("no dashboard file {path:?}")).into_response();
    };
    let fresh = request
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|tag| tag.trim() == etag));
    let mut response = if fresh {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        bytes.into_response()
    };
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(content_type(path)),
    );
    if let Ok(value) = HeaderValue::from_str(etag) {
        headers.insert(header::ETAG, value);
    }
    let cache = if path.starts_with("vendor/") {
        IMMUTABLE
    } else {
        REVALIDATE
    };
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    headers.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    response
}

/// The bytes and ETag of an embedded file (ETags computed once, on first use).
fn lookup(path: &str) -> Option<(&'static [u8], &'static str)> {
    static ETAGS: OnceLock<HashMap<&'static str, String>> = OnceLock::new();
    let etags = ETAGS.get_or_init(|| {
        let mut map = HashMap::new();
        collect(&ASSETS, &mut map);
        map
    });
    // `include_dir` paths are `/`-separated and relative; refuse anything else outright.
    if path.is_empty() || path.contains("..") || path.contains('\\') {
        return None;
    }
    let file = ASSETS.get_file(path)?;
    let etag = etags.get(path)?;
    Some((file.contents(), etag.as_str()))
}

fn collect(dir: &'static Dir<'static>, map: &mut HashMap<&'static str, String>) {
    for file in dir.files() {
        if let Some(path) = file.path().to_str() {
            let digest = sha2::Sha256::digest(file.contents());
            map.insert(path, format!("\"{}\"", hex::encode(&digest[..16])));
        }
    }
    for sub in dir.dirs() {
        collect(sub, map);
    }
}

/// The media type of a dashboard file, by its extension.
pub fn content_type(path: &str) -> &'static str {
    let extension = path.rsplit_once('.').map(|(_, e)| e).unwrap_or("");
    match extension.to_ascii_lowercase().as_str() {
        "html" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" | "map" => "application/json",
        "svg" => "image/svg+xml",
        "png" => "image/png",
        "ico" => "image/x-icon",
        "txt" | "md" => "text/plain; charset=utf-8",
        "woff2" => "font/woff2",
        _ => "application/octet-stream",
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn every_embedded_file_has_a_known_type() {
        fn walk(dir: &'static Dir<'static>) {
            for file in dir.files() {
                let path = file.path().to_str().unwrap();
                assert_ne!(
                    content_type(path),
                    "application/octet-stream",
                    "{path} would be served without a media type"
                );
            }
            dir.dirs().for_each(walk);
        }
        walk(&ASSETS);
        assert!(ASSETS.get_file("index.html").is_some());
    }

    #[test]
    fn paths_outside_the_assets_are_refused() {
        assert!(lookup("../Cargo.toml").is_none());
        assert!(lookup("").is_none());
        assert!(lookup("nope.js").is_none());
        assert!(lookup("index.html").is_some());
    }
}
