//! Poses of a model's geoms for a given `qpos`, from MuJoCo's own forward
//! kinematics (`mj_kinematics`): what a renderer draws, with no second,
//! hand-written kinematics to drift from the simulator.

use std::path::Path;
use std::sync::Arc;

use mujoco_rs::prelude::MjtGeomBase;
use mujoco_rs::prelude::{MjData, MjModel};

use crate::SimError;

/// The shape of a geom, in its own frame (MuJoCo's `geom_size` meaning).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GeomShape {
    /// The ground.
    Plane,
    /// A sphere of this radius.
    Sphere {
        /// Radius.
        radius: f64,
    },
    /// A capsule along the local z axis.
    Capsule {
        /// Radius.
        radius: f64,
        /// Half the length of the cylinder part.
        half_length: f64,
    },
    /// A cylinder along the local z axis.
    Cylinder {
        /// Radius.
        radius: f64,
        /// Half its length.
        half_length: f64,
    },
    /// A box with these half sizes along the local axes.
    Box {
        /// Half sizes.
        half: [f64; 3],
    },
    /// An ellipsoid with these semi-axes.
    Ellipsoid {
        /// Semi-axes.
        radii: [f64; 3],
    },
    /// Anything else (meshes, height fields): drawn as its bounding sphere.
    Other {
        /// MuJoCo's bounding radius.
        radius: f64,
    },
}

/// A geom of the model.
#[derive(Clone, Debug, PartialEq)]
pub struct Geom {
    /// Geom name (empty when unnamed).
    pub name: String,
    /// Index of its body (0 = world).
    pub body: usize,
    /// Shape.
    pub shape: GeomShape,
    /// RGBA colour from the model.
    pub rgba: [f32; 4],
}

/// Where every body and geom is for one `qpos`.
#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    /// Body frame origins in world coordinates (index 0 = world).
    pub body_pos: Vec<[f64; 3]>,
    /// Geom centres in world coordinates.
    pub geom_pos: Vec<[f64; 3]>,
    /// Geom orientations, row-major 3×3 (columns are the geom's axes).
    pub geom_mat: Vec<[f64; 9]>,
}

/// A model with its own data, for computing poses.
pub struct Kinematics {
    data: MjData<Arc<MjModel>>,
    geoms: Vec<Geom>,
    body_names: Vec<String>,
    body_parents: Vec<usize>,
}

impl std::fmt::Debug for Kinematics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Kinematics")
            .field("geoms", &self.geoms.len())
            .field("bodies", &self.body_names)
            .finish()
    }
}

fn name_at(names: &[u8], adr: i32) -> String {
    let start = adr.max(0) as usize;
    let end = names[start..]
        .iter()
        .position(|&b| b == 0)
        .map_or(names.len(), |p| start + p);
    String::from_utf8_lossy(&names[start..end]).into_owned()
}

impl Kinematics {
    /// Loads a model file.
    ///
    /// # Errors
    /// [`SimError::Missing`] when the file is missing, [`SimError::ModelFormat`]
    /// when MuJoCo rejects it.
    pub fn from_file(path: &Path) -> Result<Self, SimError> {
        if !path.is_file() {
            return Err(SimError::Missing {
                what: "MuJoCo model file",
                path: path.display().to_string(),
            });
        }
        let model = MjModel::from_xml(path).map_err(|e| SimError::ModelFormat {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Ok(Self::new(Arc::new(model)))
    }

    /// Wraps a loaded model.
    pub fn new(model: Arc<MjModel>) -> Self {
        let names: Vec<u8> = model.names().iter().map(|&c| c as u8).collect();
        let ngeom = model.ffi().ngeom as usize;
        let types = model.geom_type();
        let sizes = model.geom_size();
        let bodies = model.geom_bodyid();
        let rgba = model.geom_rgba();
        let rbound = model.geom_rbound();
        let name_adr = model.name_geomadr();
        let geoms = (0..ngeom)
            .map(|g| {
                let s = sizes[g];
                let shape = match types[g] {
                    MjtGeomBase::mjGEOM_PLANE => GeomShape::Plane,
                    MjtGeomBase::mjGEOM_SPHERE => GeomShape::Sphere { radius: s[0] },
                    MjtGeomBase::mjGEOM_CAPSULE => GeomShape::Capsule {
                        radius: s[0],
                        half_length: s[1],
                    },
                    MjtGeomBase::mjGEOM_CYLINDER => GeomShape::Cylinder {
                        radius: s[0],
                        half_length: s[1],
                    },
                    MjtGeomBase::mjGEOM_BOX => GeomShape::Box { half: s },
                    MjtGeomBase::mjGEOM_ELLIPSOID => GeomShape::Ellipsoid { radii: s },
                    _ => GeomShape::Other { radius: rbound[g] },
                };
                Geom {
                    name: name_at(&names, name_adr[g]),
                    body: bodies[g].max(0) as usize,
                    shape,
                    rgba: rgba[g],
                }
            })
            .collect();
        let body_names = model
            .name_bodyadr()
            .iter()
            .map(|&a| name_at(&names, a))
            .collect();
        let body_parents = model
            .body_parentid()
            .iter()
            .map(|&p| p.max(0) as usize)
            .collect();
        Kinematics {
            data: MjData::new(model),
            geoms,
            body_names,
            body_parents,
        }
    }

    /// The model's geoms.
    pub fn geoms(&self) -> &[Geom] {
        &self.geoms
    }

    /// Body names (index 0 is the world).
    pub fn body_names(&self) -> &[String] {
        &self.body_names
    }

    /// Parent of each body (the world is its own parent).
    pub fn body_parents(&self) -> &[usize] {
        &self.body_parents
    }

    /// Position coordinates of the model (`nq`).
    pub fn nq(&self) -> usize {
        self.data.qpos().len()
    }

    /// Poses for `qpos` (`mj_kinematics` only: no dynamics, no contacts).
    ///
    /// # Panics
    /// When `qpos.len()` is not [`Kinematics::nq`].
    pub fn pose(&mut self, qpos: &[f64]) -> Pose {
        assert_eq!(qpos.len(), self.nq(), "qpos length");
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.kinematics();
        Pose {
            body_pos: self.data.xpos().to_vec(),
            geom_pos: self.data.geom_xpos().to_vec(),
            geom_mat: self.data.geom_xmat().to_vec(),
        }
    }
}
