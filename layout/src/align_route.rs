//! The alignment route, named once for the pipeline's settings, the wire and the command line.

/// Global registration route of an alignment (`flyscan align --route`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "snake_case")
)]
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum AlignRoute {
    /// Landmarks first, the geometric route as the fallback.
    #[default]
    Auto,
    /// Landmarks only (the paper).
    Landmarks,
    /// FPFH features and RANSAC only.
    Geometric,
}

impl AlignRoute {
    /// Every route, in the order of the documentation.
    pub const ALL: [AlignRoute; 3] = [
        AlignRoute::Auto,
        AlignRoute::Landmarks,
        AlignRoute::Geometric,
    ];

    /// The wire name (`auto`, `landmarks`, `geometric`).
    pub fn as_str(self) -> &'static str {
        match self {
            AlignRoute::Auto => "auto",
            AlignRoute::Landmarks => "landmarks",
            AlignRoute::Geometric => "geometric",
        }
    }
}

impl std::fmt::Display for AlignRoute {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}
