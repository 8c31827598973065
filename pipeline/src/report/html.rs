//! report.html: one self-contained page (no scripts, no external assets) with the pictures as
//! relative files beside it and tables of metrics and diagnostics given as JSON values.

use crate::error::Result;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One section of the report: a heading, an optional paragraph, pictures and a table.
#[derive(Debug, Clone, Default)]
pub struct ReportSection {
    pub title: String,
    pub text: Option<String>,
    /// Picture files (PNG or SVG), inside the output folder or relative to it; an SVG twin
    /// beside a PNG is linked from it.
    pub images: Vec<PathBuf>,
    /// Metrics or diagnostics; nested objects become dotted row names.
    pub table: Option<serde_json::Value>,
}

/// The name of the page in the output folder.
pub const REPORT_FILE: &str = "report.html";

/// Escapes text for HTML content and attribute values.
fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

/// A picture's address relative to the page, with forward slashes.
fn relative(out_dir: &Path, image: &Path) -> String {
    let rel = image.strip_prefix(out_dir).unwrap_or(image);
    rel.components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

/// Rows `(name, value)` of a JSON value: objects flatten to dotted names, arrays of more than
/// eight numbers are summarised, other arrays are indexed.
fn rows(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, String)>) {
    use serde_json::Value;
    let join = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match v {
        Value::Object(map) => {
            for (k, x) in map {
                rows(&join(k), x, out);
            }
        }
        Value::Array(items) if items.len() > 8 && items.iter().all(Value::is_number) => {
            let nums: Vec<f64> = items.iter().filter_map(Value::as_f64).collect();
            let (lo, hi) = nums
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                    (a.min(*x), b.max(*x))
                });
            let mean = nums.iter().sum::<f64>() / nums.len().max(1) as f64;
            out.push((
                prefix.to_string(),
                format!(
                    "{} values, min {}, mean {}, max {}",
                    nums.len(),
                    number(lo),
                    number(mean),
                    number(hi)
                ),
            ));
        }
        Value::Array(items) if items.iter().all(|x| !x.is_object() && !x.is_array()) => {
            let parts: Vec<String> = items.iter().map(scalar).collect();
            out.push((prefix.to_string(), format!("[{}]", parts.join(", "))));
        }
        Value::Array(items) => {
            for (i, x) in items.iter().enumerate() {
                rows(&join(&i.to_string()), x, out);
            }
        }
        _ => out.push((prefix.to_string(), scalar(v))),
    }
}

fn number(x: f64) -> String {
    if x == 0.0 || (1e-3..1e6).contains(&x.abs()) {
        let s = format!("{x:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_string()
    } else if x.is_finite() {
        format!("{x:.4e}")
    } else {
        x.to_string()
    }
}

fn scalar(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Number(n) => match (n.as_i64(), n.as_u64(), n.as_f64()) {
            (Some(i), _, _) => i.to_string(),
            (_, Some(u), _) => u.to_string(),
            (_, _, Some(f)) => number(f),
            _ => n.to_string(),
        },
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Null => "—".to_string(),
        other => other.to_string(),
    }
}

/// Writes `out_dir/report.html` and returns its path. Pictures are referenced, not copied.
pub fn write_report_html(
    out_dir: &Path,
    title: &str,
    sections: &[ReportSection],
) -> Result<PathBuf> {
    write_report_page(out_dir, REPORT_FILE, title, sections)
}

/// Writes one page of the report (`file_name` in `out_dir`, e.g. the evaluation's) and
/// returns its path.
pub fn write_report_page(
    out_dir: &Path,
    file_name: &str,
    title: &str,
    sections: &[ReportSection],
) -> Result<PathBuf> {
    let mut page = String::new();
    let _ = write!(
        page,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n\
         <title>{t}</title>\n<style>\n\
         body {{ font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 1250px; padding: 0 1rem; color: #222; }}\n\
         h1 {{ font-size: 1.6rem; }} h2 {{ font-size: 1.25rem; margin-top: 2.2rem; border-bottom: 1px solid #ddd; }}\n\
         figure {{ margin: 1rem 0; }} img {{ max-width: 100%; height: auto; border: 1px solid #eee; }}\n\
         table {{ border-collapse: collapse; font-size: 0.9rem; }}\n\
         td, th {{ border: 1px solid #ddd; padding: 0.25rem 0.6rem; text-align: left; }}\n\
         td.v {{ font-family: ui-monospace, monospace; }}\n\
         </style>\n</head>\n<body>\n<h1>{t}</h1>\n",
        t = escape(title)
    );
    for s in sections {
        let _ = writeln!(page, "<section>\n<h2>{}</h2>", escape(&s.title));
        if let Some(text) = &s.text {
            let _ = writeln!(page, "<p>{}</p>", escape(text));
        }
        for img in &s.images {
            let src = relative(out_dir, img);
            let svg = img.with_extension("svg");
            let is_png = img
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("png"));
            let alt = img
                .file_stem()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let picture = format!("<img src=\"{}\" alt=\"{}\">", escape(&src), escape(&alt));
            let linked = if is_png && out_dir.join(relative(out_dir, &svg)).exists() {
                format!(
                    "<a href=\"{}\">{picture}</a>",
                    escape(&relative(out_dir, &svg))
                )
            } else {
                picture
            };
            let _ = writeln!(page, "<figure>{linked}</figure>");
        }
        if let Some(table) = &s.table {
            let mut r = Vec::new();
            rows("", table, &mut r);
            page.push_str("<table>\n<tr><th>name</th><th>value</th></tr>\n");
            for (k, v) in r {
                let _ = writeln!(
                    page,
                    "<tr><td>{}</td><td class=\"v\">{}</td></tr>",
                    escape(&k),
                    escape(&v)
                );
            }
            page.push_str("</table>\n");
        }
        page.push_str("</section>\n");
    }
    page.push_str("</body>\n</html>\n");
    let path = out_dir.join(file_name);
    crate::formats::write_atomically(&path, page.as_bytes())?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn tables_flatten_and_escape() {
        let mut r = Vec::new();
        rows(
            "",
            &json!({"method": {"ate_m": 0.0123456, "n": 3}, "name": "<x>", "v": [1, 2], "long": (0..20).collect::<Vec<_>>()}),
            &mut r,
        );
        assert!(r.contains(&("method.ate_m".into(), "0.0123".into())));
        assert!(r.contains(&("method.n".into(), "3".into())));
        assert!(r.contains(&("v".into(), "[1, 2]".into())));
        assert!(
            r.iter()
                .any(|(k, v)| k == "long" && v.starts_with("20 values"))
        );
        assert_eq!(
            escape("<a href=\"x\">&"),
            "&lt;a href=&quot;x&quot;&gt;&amp;"
        );
        assert_eq!(number(1.5e-6), "1.5000e-6");
    }
}
