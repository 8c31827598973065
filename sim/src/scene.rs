//! The two scenes (a temple compound and a factory hall) as textured triangle meshes in the
//! scene frame S (x east, y north, z up, ground at z = 0), their lighting and sky, and ray
//! casting through the BVH. Geometry depends only on the scene kind, never on the seed, so
//! every capture of one scene shares the frame S.

use crate::bvh::{Bvh, Hit};
use crate::material::{Appearance, Material};
use crate::mesh::{MaterialId, MeshBuilder};
use nalgebra::Vector3;
use std::fmt;
use std::str::FromStr;

/// Which scene to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneKind {
    /// Towers up to 30 m, walls, a courtyard, stairs, carvings.
    Temple,
    /// A 40 x 20 x 12 m factory hall with machines and racks.
    Hall,
}

impl FromStr for SceneKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "temple" => Ok(SceneKind::Temple),
            "hall" => Ok(SceneKind::Hall),
            _ => Err(format!("unknown scene {s:?} (temple or hall)")),
        }
    }
}

impl fmt::Display for SceneKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SceneKind::Temple => "temple",
            SceneKind::Hall => "hall",
        })
    }
}

/// A known point of the scene for checking projections: the inner corner of a checkerboard.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker {
    /// A corner where four squares meet, in S.
    pub corner_s: [f64; 3],
    /// The board's outward normal.
    pub normal_s: [f64; 3],
    /// Side of one square in metres.
    pub square_m: f64,
}

/// A ray's hit with the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceHit {
    /// Distance along the ray.
    pub t: f64,
    /// The hit point in S.
    pub point: Vector3<f64>,
    /// Unit surface normal, turned toward the ray's origin.
    pub normal: Vector3<f64>,
    pub material: MaterialId,
}

/// A built scene: geometry, materials, lighting.
#[derive(Debug, Clone)]
pub struct Scene {
    pub kind: SceneKind,
    bvh: Bvh,
    materials: Vec<Material>,
    /// Unit direction toward the main light (the sun, or the skylights indoors).
    pub light_dir: Vector3<f64>,
    pub light: f32,
    pub ambient: f32,
    /// Whether rays that miss see a sky (outdoors) or nothing is open (indoors).
    pub outdoor: bool,
    /// Checkerboard corners with known positions.
    pub markers: Vec<Marker>,
}

impl Scene {
    /// Builds a scene; deterministic and independent of any seed.
    pub fn build(kind: SceneKind) -> Scene {
        let mut b = Builder::default();
        match kind {
            SceneKind::Temple => temple(&mut b),
            SceneKind::Hall => hall(&mut b),
        }
        let (light_dir, light, ambient, outdoor) = match kind {
            SceneKind::Temple => (Vector3::new(0.45, -0.35, 0.82).normalize(), 0.75, 0.3, true),
            SceneKind::Hall => (Vector3::new(0.2, 0.1, 0.97).normalize(), 0.45, 0.5, false),
        };
        Scene {
            kind,
            bvh: Bvh::build(b.mesh.triangles),
            materials: b.materials,
            light_dir,
            light,
            ambient,
            outdoor,
            markers: b.markers,
        }
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.bvh.triangles().len()
    }

    /// The nearest surface along `origin + t dir` (dir of unit length), within `t_max`.
    pub fn cast(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        t_max: f64,
    ) -> Option<SurfaceHit> {
        let hit = self.bvh.intersect(origin, dir, t_max)?;
        Some(self.surface_hit(origin, dir, hit))
    }

    /// [`Scene::cast`] for camera rays: the distance stays at the f32 traversal's precision
    /// (micrometres), which texturing a pixel does not notice.
    pub fn cast_view(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        t_max: f64,
    ) -> Option<SurfaceHit> {
        let hit = self.bvh.intersect_coarse(origin, dir, t_max)?;
        Some(self.surface_hit(origin, dir, hit))
    }

    fn surface_hit(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, hit: Hit) -> SurfaceHit {
        let mut n = self.bvh.normal(hit.triangle);
        if n.dot(dir) > 0.0 {
            n = -n;
        }
        SurfaceHit {
            t: hit.t,
            point: origin + dir * hit.t,
            normal: n,
            material: self.bvh.triangles()[hit.triangle as usize].material,
        }
    }

    /// Reflectance and tint of a hit for a sample covering `fw` metres.
    pub fn appearance(&self, hit: &SurfaceHit, fw: f64) -> Appearance {
        match self.materials.get(hit.material as usize) {
            Some(m) => m.appearance(&hit.point, &hit.normal, fw),
            None => Appearance {
                reflectance: 0.5,
                tint: [1.0; 3],
            },
        }
    }

    /// Lambertian irradiance factor of a surface with normal `n`: ambient plus direct light.
    pub fn irradiance(&self, n: &Vector3<f64>) -> f32 {
        self.ambient + self.light * (n.dot(&self.light_dir).max(0.0) as f32)
    }

    /// Linear RGB radiance of a ray that hits nothing: a sky gradient outdoors.
    pub fn sky(&self, dir: &Vector3<f64>) -> [f32; 3] {
        if !self.outdoor {
            return [0.02, 0.02, 0.02];
        }
        let e = dir.z.clamp(0.0, 1.0) as f32;
        let horizon = [0.78, 0.84, 0.93];
        let zenith = [0.28, 0.45, 0.82];
        let s = e.sqrt();
        [
            horizon[0] + (zenith[0] - horizon[0]) * s,
            horizon[1] + (zenith[1] - horizon[1]) * s,
            horizon[2] + (zenith[2] - horizon[2]) * s,
        ]
    }

    /// Distance from `p` to the nearest surface, if within `max_dist` (for checks and tests).
    pub fn distance_to_surface(&self, p: &Vector3<f64>, max_dist: f64) -> Option<f64> {
        self.bvh.distance_to(p, max_dist)
    }

    /// The default mean camera position for a motion: hanging above the courtyard / hall floor
    /// for `hanging`, 1.6 m above the ground otherwise.
    pub fn default_origin(kind: SceneKind, hanging: bool) -> [f64; 3] {
        match (kind, hanging) {
            (SceneKind::Temple, true) => [-36.0, -16.0, 17.0],
            (SceneKind::Temple, false) => [-36.0, -16.0, 1.6],
            (SceneKind::Hall, true) => [-3.0, 0.0, 8.0],
            (SceneKind::Hall, false) => [-3.0, 0.0, 1.6],
        }
    }
}

#[derive(Default)]
struct Builder {
    mesh: MeshBuilder,
    materials: Vec<Material>,
    markers: Vec<Marker>,
}

impl Builder {
    fn material(&mut self, m: Material) -> MaterialId {
        self.materials.push(m);
        (self.materials.len() - 1) as MaterialId
    }

    /// A checkerboard of `cols x rows` squares on a thin board proud of a wall facing
    /// `facing` (±x or ±y); (a, z0) is the lower-left corner of the squares along the wall.
    #[allow(clippy::too_many_arguments)]
    fn checkerboard(
        &mut self,
        wall: f64,
        facing: (char, f64),
        a0: f64,
        z0: f64,
        cols: u32,
        rows: u32,
        square: f64,
    ) {
        let margin = 0.1;
        let depth = 0.04;
        let face = wall + facing.1 * depth;
        let (origin, normal) = match facing.0 {
            'x' => ([face, a0, z0], [facing.1, 0.0, 0.0]),
            _ => ([a0, face, z0], [0.0, facing.1, 0.0]),
        };
        let m = self.material(Material::Checker {
            square_m: square,
            origin,
            cols,
            rows,
        });
        let (a1, z1) = (a0 + square * f64::from(cols), z0 + square * f64::from(rows));
        let (w0, w1) = (wall.min(face), wall.max(face));
        match facing.0 {
            'x' => self.mesh.cuboid(
                [w0, a0 - margin, z0 - margin],
                [w1, a1 + margin, z1 + margin],
                m,
            ),
            _ => self.mesh.cuboid(
                [a0 - margin, w0, z0 - margin],
                [a1 + margin, w1, z1 + margin],
                m,
            ),
        }
        // Every inner corner is a marker.
        for i in 1..cols {
            for j in 1..rows {
                let a = a0 + square * f64::from(i);
                let z = z0 + square * f64::from(j);
                let corner = match facing.0 {
                    'x' => [face, a, z],
                    _ => [a, face, z],
                };
                self.markers.push(Marker {
                    corner_s: corner,
                    normal_s: normal,
                    square_m: square,
                });
            }
        }
    }

    /// A sign board on a post, facing ±y.
    fn sign_on_post(&mut self, x: f64, y: f64, salt: u32, post: MaterialId) {
        let m = self.material(Material::Sign { char_m: 0.09, salt });
        self.mesh.prism(x, y, 0.06, 0.0, 1.4, 6, post);
        self.mesh
            .cuboid([x - 0.8, y - 0.04, 1.4], [x + 0.8, y + 0.04, 2.3], m);
    }
}

fn stone(course: f64, block: f64, albedo: f32, carve: f32, tint: [f32; 3], salt: u32) -> Material {
    Material::Stone {
        course_m: course,
        block_m: block,
        mortar_m: 0.025,
        albedo,
        variation: 0.45,
        carve_prob: carve,
        tint,
        salt,
    }
}

fn temple(b: &mut Builder) {
    let ground = b.material(Material::Ground { court_half_m: 50.0 });
    let wall = b.material(stone(0.45, 1.0, 0.55, 0.1, [1.1, 1.0, 0.86], 1));
    let laterite = b.material(stone(0.5, 0.9, 0.38, 0.02, [1.18, 0.9, 0.74], 2));
    let tower = b.material(stone(0.4, 0.8, 0.5, 0.22, [1.02, 0.99, 0.92], 3));
    let relief = b.material(stone(0.3, 0.5, 0.5, 0.85, [1.06, 1.0, 0.9], 4));
    let roof = b.material(stone(0.22, 0.35, 0.32, 0.0, [0.95, 0.9, 0.85], 5));
    let dark = b.material(stone(0.35, 0.6, 0.2, 0.5, [1.0, 0.95, 0.9], 6));
    let steps = b.material(stone(0.25, 0.7, 0.5, 0.0, [1.05, 1.0, 0.9], 7));
    let post = b.material(Material::Painted {
        color: [0.25, 0.2, 0.15],
        panel_m: [0.5, 0.5],
        salt: 8,
    });
    let m = &mut b.mesh;

    // Ground in 20 m tiles (keeps the BVH tight).
    for i in -10..10 {
        for j in -10..10 {
            let (x, y) = (f64::from(i) * 20.0, f64::from(j) * 20.0);
            m.panel_z(0.0, x, x + 20.0, y, y + 20.0, ground);
        }
    }

    // Outer enclosure wall with a gate on each side.
    let (w_in, w_out, h) = (50.0, 51.6, 5.0);
    for s in [-1.0f64, 1.0] {
        for (a0, a1) in [(-w_out, -4.0), (4.0, w_out)] {
            let (lo, hi) = (s * w_in, s * w_out);
            let (lo, hi) = (lo.min(hi), lo.max(hi));
            m.cuboid([lo, a0, 0.0], [hi, a1, h], wall);
            m.cuboid([a0, lo, 0.0], [a1, hi, h], wall);
            // Coping and pilasters on the inner face.
            m.cuboid([lo - 0.15, a0, h], [hi + 0.15, a1, h + 0.3], roof);
            m.cuboid([a0, lo - 0.15, h], [a1, hi + 0.15, h + 0.3], roof);
            let mut a = a0 + 2.0;
            while a < a1 - 1.0 {
                let face = s * w_in;
                let (p0, p1) = (face - s * 0.3, face);
                let (p0, p1) = (p0.min(p1), p0.max(p1));
                m.cuboid([p0, a - 0.25, 0.0], [p1, a + 0.25, h - 0.4], wall);
                m.cuboid([a - 0.25, p0, 0.0], [a + 0.25, p1, h - 0.4], wall);
                a += 6.0;
            }
        }
        // Gate towers and a lintel across each gate.
        let mid = s * 0.5 * (w_in + w_out);
        for g in [-6.0, 6.0] {
            m.block(mid, g, 1.6, 2.0, 0.0, 9.0, tower);
            m.frustum(mid, g, 1.6, 0.3, 9.0, 13.0, tower);
            m.block(g, mid, 2.0, 1.6, 0.0, 9.0, tower);
            m.frustum(g, mid, 1.6, 0.3, 9.0, 13.0, tower);
        }
        m.block(mid, 0.0, 1.0, 4.0, 4.0, 5.6, relief);
        m.block(0.0, mid, 4.0, 1.0, 4.0, 5.6, relief);
    }

    // Central terrace with a cornice and stairs on four sides.
    m.block(0.0, 0.0, 22.0, 22.0, 0.0, 4.0, laterite);
    m.block(0.0, 0.0, 22.3, 22.3, 3.55, 3.85, roof);
    m.block(0.0, 0.0, 22.2, 22.2, 0.0, 0.5, laterite);
    let (n_steps, rise, run) = (16, 0.25, 0.4);
    for s in [-1.0f64, 1.0] {
        let start = s * (22.0 + run * f64::from(n_steps));
        m.stairs(start, 0.0, 3.0, n_steps, rise, run, -s, false, steps);
        m.stairs(start, 0.0, 3.0, n_steps, rise, run, -s, true, steps);
        // Lions at the foot of the stairs.
        for side in [-3.6, 3.6] {
            let foot = start + s * 0.6;
            for (cx, cy) in [(foot, side), (side, foot)] {
                m.block(cx, cy, 0.4, 0.4, 0.0, 0.8, dark);
                m.block(cx, cy, 0.3, 0.3, 0.8, 1.6, tower);
                m.block(cx, cy, 0.22, 0.22, 1.6, 1.9, dark);
            }
        }
    }

    // Inner gallery wall on the terrace with doorways and carved reliefs on its outer face.
    let (g_in, g_out, gz0, gz1) = (19.0, 20.0, 4.0, 7.5);
    for s in [-1.0f64, 1.0] {
        let (lo, hi) = ((s * g_in).min(s * g_out), (s * g_in).max(s * g_out));
        for (a0, a1) in [(-g_out, -1.5), (1.5, g_out)] {
            m.cuboid([lo, a0, gz0], [hi, a1, gz1], wall);
            m.cuboid([a0, lo, gz0], [a1, hi, gz1], wall);
        }
        m.cuboid([lo, -1.5, 6.5], [hi, 1.5, gz1], relief);
        m.cuboid([-1.5, lo, 6.5], [1.5, hi, gz1], relief);
        m.cuboid(
            [lo - 0.2, -g_out - 0.2, gz1],
            [hi + 0.2, g_out + 0.2, gz1 + 0.5],
            roof,
        );
        m.cuboid(
            [-g_out - 0.2, lo - 0.2, gz1],
            [g_out + 0.2, hi + 0.2, gz1 + 0.5],
            roof,
        );
        let face = s * g_out;
        let (r0, r1) = ((face).min(face + s * 0.08), (face).max(face + s * 0.08));
        for row in 0..3 {
            let z = 4.6 + f64::from(row) * 0.9;
            let mut a: f64 = -18.6;
            while a < 18.6 {
                if a.abs() > 2.2 {
                    m.cuboid([r0, a, z], [r1, a + 0.5, z + 0.6], relief);
                    m.cuboid([a, r0, z], [a + 0.5, r1, z + 0.6], relief);
                }
                a += 0.8;
            }
        }
    }

    // Central tower: stepped tiers with cornices and false doors, then the spire to 30 m.
    for k in 0..5 {
        let half = 8.0 - 1.2 * f64::from(k);
        let z0 = 4.0 + 3.0 * f64::from(k);
        m.block(0.0, 0.0, half, half, z0, z0 + 3.0, tower);
        m.block(
            0.0,
            0.0,
            half + 0.25,
            half + 0.25,
            z0 + 2.55,
            z0 + 2.85,
            roof,
        );
        for s in [-1.0f64, 1.0] {
            let f = s * half;
            let (d0, d1) = (f.min(f + s * 0.06), f.max(f + s * 0.06));
            m.cuboid([d0, -0.7, z0 + 0.2], [d1, 0.7, z0 + 2.3], dark);
            m.cuboid([-0.7, d0, z0 + 0.2], [0.7, d1, z0 + 2.3], dark);
        }
    }
    m.frustum(0.0, 0.0, 2.0, 0.4, 19.0, 28.5, tower);
    m.prism(0.0, 0.0, 0.4, 28.5, 29.3, 8, roof);
    m.frustum(0.0, 0.0, 0.4, 0.0, 29.3, 30.0, tower);

    // Four corner towers.
    for (cx, cy) in [(-14.0, -14.0), (14.0, -14.0), (14.0, 14.0), (-14.0, 14.0)] {
        for k in 0..4 {
            let half = 3.2 - 0.5 * f64::from(k);
            let z0 = 4.0 + 2.8 * f64::from(k);
            m.block(cx, cy, half, half, z0, z0 + 2.8, tower);
            m.block(cx, cy, half + 0.15, half + 0.15, z0 + 2.4, z0 + 2.6, roof);
        }
        m.frustum(cx, cy, 1.2, 0.2, 15.2, 20.0, tower);
    }

    // Two libraries with pitched roofs and dark doorways.
    for cx in [-35.0, 35.0] {
        let cy = 34.0;
        m.block(cx, cy, 4.4, 2.9, 0.0, 0.6, laterite);
        m.block(cx, cy, 4.0, 2.5, 0.6, 5.0, wall);
        let v = |x: f64, y: f64, z: f64| Vector3::new(cx + x, cy + y, z);
        m.quad(
            v(-4.3, -2.8, 5.0),
            v(4.3, -2.8, 5.0),
            v(4.3, 0.0, 7.0),
            v(-4.3, 0.0, 7.0),
            roof,
        );
        m.quad(
            v(-4.3, 2.8, 5.0),
            v(4.3, 2.8, 5.0),
            v(4.3, 0.0, 7.0),
            v(-4.3, 0.0, 7.0),
            roof,
        );
        m.tri(
            v(-4.0, -2.5, 5.0),
            v(-4.0, 2.5, 5.0),
            v(-4.0, 0.0, 6.8),
            relief,
        );
        m.tri(
            v(4.0, -2.5, 5.0),
            v(4.0, 2.5, 5.0),
            v(4.0, 0.0, 6.8),
            relief,
        );
        m.cuboid([cx - 0.8, cy - 2.56, 0.6], [cx + 0.8, cy - 2.5, 3.0], dark);
    }

    // Colonnades along the courtyard (x = ±40) with architraves.
    for s in [-1.0f64, 1.0] {
        let x = s * 40.0;
        let mut y = -30.0;
        while y <= 30.0 {
            m.prism(x, y, 0.35, 0.0, 3.5, 8, wall);
            m.block(x, y, 0.45, 0.45, 3.5, 3.75, roof);
            y += 4.0;
        }
        m.block(x, 0.0, 0.5, 30.5, 3.75, 4.3, relief);
    }

    // Stelae scattered in the courtyard (fixed layout).
    for (k, (x, y)) in [
        (-30.0, -34.0),
        (-44.0, -26.0),
        (-26.0, -40.0),
        (30.0, -30.0),
        (-44.0, 10.0),
    ]
    .iter()
    .enumerate()
    {
        let k = k as f64;
        m.block(*x, *y, 0.5, 0.3, 0.0, 0.4, laterite);
        m.block(*x, *y, 0.35, 0.15, 0.4, 1.8 + 0.2 * k, relief);
    }

    // Checkerboard targets and signs around the default rig position (-36, -16).
    b.checkerboard(-w_in, ('x', 1.0), -18.0, 1.2, 6, 4, 0.3);
    b.checkerboard(-22.0, ('x', -1.0), -14.0, 1.0, 6, 4, 0.3);
    b.checkerboard(-w_in, ('y', 1.0), -40.0, 1.2, 6, 4, 0.3);
    b.checkerboard(w_in, ('y', -1.0), -35.0, 1.5, 8, 5, 0.25);
    b.checkerboard(-w_in, ('x', 1.0), 13.0, 1.4, 6, 4, 0.3);
    b.sign_on_post(-30.0, -24.0, 101, post);
    b.sign_on_post(-42.0, -8.0, 102, post);
    b.sign_on_post(-28.0, -6.0, 103, post);
    b.sign_on_post(-40.0, -40.0, 104, post);
}

fn hall(b: &mut Builder) {
    let floor = b.material(Material::Concrete {
        joint_m: 4.0,
        salt: 21,
    });
    let wall = b.material(Material::Painted {
        color: [0.62, 0.64, 0.66],
        panel_m: [1.0, 3.0],
        salt: 22,
    });
    let dado = b.material(Material::Painted {
        color: [0.3, 0.32, 0.36],
        panel_m: [2.0, 1.2],
        salt: 23,
    });
    let ceiling = b.material(Material::Painted {
        color: [0.45, 0.45, 0.47],
        panel_m: [2.0, 2.0],
        salt: 24,
    });
    let window = b.material(Material::Stone {
        course_m: 1.2,
        block_m: 1.5,
        mortar_m: 0.1,
        albedo: 0.85,
        variation: 0.08,
        carve_prob: 0.0,
        tint: [0.95, 1.0, 1.08],
        salt: 25,
    });
    let steel = b.material(Material::Painted {
        color: [0.2, 0.3, 0.55],
        panel_m: [1.5, 1.5],
        salt: 26,
    });
    let yellow = b.material(Material::Painted {
        color: [0.75, 0.62, 0.12],
        panel_m: [2.0, 0.6],
        salt: 27,
    });
    let machine_colors = [
        [0.25, 0.45, 0.3],
        [0.55, 0.55, 0.5],
        [0.2, 0.35, 0.6],
        [0.7, 0.35, 0.12],
        [0.4, 0.4, 0.42],
    ];
    let machines: Vec<MaterialId> = machine_colors
        .iter()
        .enumerate()
        .map(|(k, c)| {
            b.material(Material::Painted {
                color: *c,
                panel_m: [0.8, 0.6],
                salt: 30 + k as u32,
            })
        })
        .collect();
    let orange = b.material(Material::Painted {
        color: [0.8, 0.4, 0.08],
        panel_m: [2.25, 0.15],
        salt: 40,
    });
    let crate_m = b.material(Material::Painted {
        color: [0.55, 0.42, 0.28],
        panel_m: [0.6, 0.5],
        salt: 41,
    });
    let m = &mut b.mesh;
    let (hx, hy, hz) = (20.0, 10.0, 12.0);

    // Shell in 4 m tiles: floor, ceiling, walls (a dark dado, panels, a band of windows).
    let mut x = -hx;
    while x < hx {
        let mut y = -hy;
        while y < hy {
            m.panel_z(0.0, x, x + 4.0, y, y + 4.0, floor);
            m.panel_z(hz, x, x + 4.0, y, y + 4.0, ceiling);
            y += 4.0;
        }
        for s in [-hy, hy] {
            m.panel_y(s, x, x + 4.0, 0.0, 1.2, dado);
            m.panel_y(s, x, x + 4.0, 1.2, 7.6, wall);
            m.panel_y(s, x, x + 4.0, 7.6, 10.0, window);
            m.panel_y(s, x, x + 4.0, 10.0, hz, wall);
        }
        x += 4.0;
    }
    let mut y = -hy;
    while y < hy {
        for s in [-hx, hx] {
            m.panel_x(s, y, y + 4.0, 0.0, 1.2, dado);
            m.panel_x(s, y, y + 4.0, 1.2, hz, wall);
        }
        y += 4.0;
    }
    // Columns, crane runway, roof trusses and purlins.
    let mut x = -hx + 2.5;
    while x < hx {
        for s in [-1.0f64, 1.0] {
            m.block(x, s * (hy - 0.3), 0.25, 0.3, 0.0, hz, steel);
        }
        m.block(x, 0.0, 0.15, hy, 10.6, 11.2, steel);
        x += 5.0;
    }
    for s in [-1.0f64, 1.0] {
        m.block(0.0, s * 9.2, hx - 0.1, 0.25, 8.8, 9.4, yellow);
    }
    for y in [-6.0, 0.0, 6.0] {
        m.block(0.0, y, hx - 0.1, 0.1, 11.2, 11.5, steel);
    }
    // The crane bridge and its trolley.
    m.block(11.0, 0.0, 0.4, 9.0, 9.4, 10.1, yellow);
    m.block(11.0, 2.0, 0.9, 0.8, 8.7, 9.4, machines[4]);

    // Machines on both sides of the central aisle (|y| < 3 stays clear).
    m.block(-12.0, 6.0, 2.0, 1.2, 0.0, 2.2, machines[0]);
    m.block(-12.0, 6.0, 1.4, 0.8, 2.2, 2.7, machines[1]);
    m.block(-9.5, 6.9, 0.4, 0.4, 0.0, 2.0, machines[2]);
    m.block(-4.0, 7.0, 1.5, 1.5, 0.0, 3.5, machines[3]);
    m.block(-4.0, 7.0, 1.8, 1.0, 3.5, 4.5, machines[1]);
    m.prism(4.0, 6.5, 1.2, 0.0, 5.0, 24, machines[1]);
    m.prism(7.0, 6.5, 1.0, 0.0, 4.0, 24, machines[2]);
    m.cylinder_x(4.0, 7.0, 6.5, 3.5, 0.15, 12, steel);
    m.block(-6.0, -5.0, 8.0, 0.4, 0.7, 0.9, machines[4]);
    let mut x = -13.5;
    while x < 2.0 {
        m.block(x, -5.0, 0.05, 0.35, 0.0, 0.7, steel);
        x += 1.5;
    }
    for (k, x) in [-12.0, -9.2, -6.1, -2.0, 0.7].iter().enumerate() {
        let s = 0.2 + 0.05 * k as f64;
        m.block(*x, -5.0, s, 0.3, 0.9, 0.9 + 2.0 * s, crate_m);
    }
    m.block(6.0, -6.0, 2.5, 0.8, 0.0, 1.4, machines[0]);
    m.cylinder_x(8.5, 9.3, -6.0, 1.0, 0.35, 16, steel);
    m.block(-13.0, -7.2, 2.5, 1.8, 0.0, 3.0, machines[2]);
    m.stairs(
        -13.0 + 2.5 + 1.6,
        -7.2,
        0.5,
        8,
        0.375,
        0.2,
        -1.0,
        false,
        steel,
    );
    m.block(-13.0, -5.45, 2.5, 0.03, 3.0, 4.0, yellow);

    // Racks at the east end: posts, beams, crates on the shelves.
    for (ri, rx) in [15.0, 18.2].iter().enumerate() {
        let mut y = -9.0;
        while y <= 9.0 + 1e-9 {
            m.block(*rx - 0.5, y, 0.05, 0.05, 0.0, 6.0, steel);
            m.block(*rx + 0.5, y, 0.05, 0.05, 0.0, 6.0, steel);
            y += 2.25;
        }
        for (li, z) in [0.15, 1.65, 3.15, 4.65].iter().enumerate() {
            m.block(*rx - 0.5, 0.0, 0.05, 9.0, *z, *z + 0.15, orange);
            m.block(*rx + 0.5, 0.0, 0.05, 9.0, *z, *z + 0.15, orange);
            for bay in 0..8 {
                let y0 = -9.0 + 2.25 * f64::from(bay);
                let h = crate::texture::hash01(ri as i64, li as i64, i64::from(bay), 42);
                if h < 0.8 {
                    let w = 0.6 + 0.9 * f64::from(h);
                    let ht = 0.5 + 0.8 * f64::from(h);
                    m.cuboid(
                        [*rx - 0.4, y0 + 0.2, *z + 0.15],
                        [*rx + 0.4, y0 + 0.2 + w, *z + 0.15 + ht],
                        crate_m,
                    );
                }
            }
        }
    }
    // Targets and signs.
    b.checkerboard(-hx, ('x', 1.0), -1.5, 1.2, 6, 4, 0.3);
    b.checkerboard(hy, ('y', -1.0), -6.9, 1.6, 6, 4, 0.3);
    b.checkerboard(-hy, ('y', 1.0), -6.0, 1.6, 6, 4, 0.3);
    b.checkerboard(-hx, ('x', 1.0), 4.0, 6.0, 8, 6, 0.25);
    for (k, (x, s)) in [(-16.0, -1.0), (-1.0, 1.0), (9.0, -1.0), (-10.0, 1.0)]
        .iter()
        .enumerate()
    {
        let msign = b.material(Material::Sign {
            char_m: 0.12,
            salt: 200 + k as u32,
        });
        let y = s * hy - s * 0.04;
        let (y0, y1) = (y.min(s * hy), y.max(s * hy));
        b.mesh
            .cuboid([*x - 1.0, y0, 2.5], [*x + 1.0, y1, 3.5], msign);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_build_and_rays_hit_the_ground() {
        for kind in [SceneKind::Temple, SceneKind::Hall] {
            let s = Scene::build(kind);
            assert!(s.triangle_count() > 1000, "{kind}: {}", s.triangle_count());
            let o = Vector3::from(Scene::default_origin(kind, true));
            let hit = s.cast(&o, &-Vector3::z(), 1e3).expect("ground below");
            assert!(hit.point.z.abs() < 1e-9, "{kind}: {}", hit.point);
            assert!(hit.normal.z > 0.99);
            // The default static position is in open space.
            let p = Vector3::from(Scene::default_origin(kind, false));
            assert!(s.distance_to_surface(&p, 10.0).is_some_and(|d| d > 1.0));
        }
        let hall = Scene::build(SceneKind::Hall);
        let o = Vector3::from(Scene::default_origin(SceneKind::Hall, true));
        assert!(
            hall.cast(&o, &Vector3::z(), 1e3).is_some(),
            "the hall is closed"
        );
        assert_eq!("temple".parse::<SceneKind>(), Ok(SceneKind::Temple));
        assert!("moon".parse::<SceneKind>().is_err());
    }

    #[test]
    fn markers_lie_on_their_boards() {
        for kind in [SceneKind::Temple, SceneKind::Hall] {
            let s = Scene::build(kind);
            assert!(!s.markers.is_empty());
            for mk in &s.markers {
                let c = Vector3::from(mk.corner_s);
                let n = Vector3::from(mk.normal_s);
                let hit = s.cast(&(c + n * 0.5), &-n, 1.0).expect("board");
                assert!((hit.point - c).norm() < 1e-6, "{kind}: {:?}", mk.corner_s);
            }
        }
    }
}
