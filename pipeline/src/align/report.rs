//! The multiway alignment's report (`multiway.md` in the output folder): a table of every
//! candidate pair (overlap, residual, inliers, whether the graph kept it and why) and one of
//! every scan (pose and one-sigma uncertainty), readable without tools.

use super::diagnostics::MultiwayDiagnostics;
use super::pose_graph::EdgeVerdict;
use std::fmt::Write;

fn verdict_word(v: Option<EdgeVerdict>) -> &'static str {
    match v {
        Some(EdgeVerdict::Kept) => "kept",
        Some(EdgeVerdict::KeptBridge) => "kept (only link)",
        Some(EdgeVerdict::Cut) => "CUT",
        None => "not registered",
    }
}

/// The report as Markdown.
pub fn multiway_report(m: &MultiwayDiagnostics) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Multiway alignment\n");
    let _ = writeln!(
        s,
        "{} candidate pairs, {} registered, {} cut by the pose graph; graph solved in {} \
         iterations (converged: {}), joint refinement {} rounds ({} iterations).\n",
        m.candidate_pairs,
        m.registered_pairs,
        m.cut_pairs,
        m.graph_iterations,
        m.graph_converged,
        m.joint_rounds,
        m.joint_iterations
    );
    let _ = writeln!(s, "## Pairs\n");
    let _ = writeln!(
        s,
        "| source → target | route | overlap | residual mm | inliers | free-space conflicts | \
         graph disagreement mm | weight | verdict | why |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for p in &m.pairs {
        let route = p
            .route
            .map(|r| format!("{r:?}").to_lowercase())
            .unwrap_or_else(|| "–".into());
        let _ = writeln!(
            s,
            "| {} → {} | {}{}{} | {:.3} | {:.2} | {} | {} | {} | {} | {} | {} |",
            p.source_name,
            p.target_name,
            route,
            if p.re_registered { ", again" } else { "" },
            if p.loop_closure { ", loop" } else { "" },
            p.overlap,
            p.residual_m * 1e3,
            p.inliers,
            p.free_space_conflicts
                .map_or("–".into(), |c| format!("{:.2} %", c * 100.0)),
            p.graph_displacement_m
                .map_or("–".into(), |d| format!("{:.2}", d * 1e3)),
            p.weight.map_or("–".into(), |w| format!("{w:.3}")),
            verdict_word(p.verdict),
            p.reason
        );
    }
    let _ = writeln!(s, "\n## Scans\n");
    let _ = writeln!(
        s,
        "| scan | translation m | rotation wxyz | σ rotation deg (x, y, z) | σ translation mm \
         (x, y, z) | kept pairs |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for c in &m.scans {
        let t = c.translation_m;
        let q = c.rotation_wxyz;
        let sr = c.sigma_rotation_deg.map_or("–".into(), |v| {
            format!("{:.5}, {:.5}, {:.5}", v[0], v[1], v[2])
        });
        let st = c.sigma_translation_m.map_or("–".into(), |v| {
            format!("{:.3}, {:.3}, {:.3}", v[0] * 1e3, v[1] * 1e3, v[2] * 1e3)
        });
        let _ = writeln!(
            s,
            "| {} | {:.4}, {:.4}, {:.4} | {:.6}, {:.6}, {:.6}, {:.6} | {} | {} | {} |",
            c.name, t[0], t[1], t[2], q[0], q[1], q[2], q[3], sr, st, c.pairs_kept
        );
    }
    let _ = writeln!(
        s,
        "\nUncertainties are formal (each pair's residuals taken as independent), about each \
         scan's centroid in the first scan's axes; the first scan fixes the frame."
    );
    s
}
