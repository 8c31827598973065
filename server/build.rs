//! Rebuilds the server when the dashboard's assets (web/, embedded by `crate::web`) change:
//! `include_dir!` alone does not tell cargo which files it read.

fn main() {
    println!("cargo:rerun-if-changed=../web");
}
