//! A coil model of either kind, as the jobs take it.

use std::path::Path;

use crate::field::{CoilField, ModelKind};
use crate::geometry::GeometricModel;
use crate::io::{self, GeometryFile};
use crate::model::Model;
use crate::types::ModelFile;

/// The coils' fields: a VSH model fitted to a mapping (model.json) or a geometric one
/// (geometry.json), each with its file record.
pub enum CoilModel {
    /// model.json: the model and its fit statistics.
    Vsh(Box<(Model, ModelFile)>),
    /// geometry.json.
    Geometry(Box<GeometryFile>),
}

impl CoilModel {
    /// Reads `path` as model.json or geometry.json, by its `format` string. A file error names the
    /// file; any other (a record that validates but makes no model) does not.
    pub fn read(path: &Path) -> crate::Result<CoilModel> {
        Ok(match io::sniff_model_kind(path)? {
            ModelKind::Vsh => {
                let file = io::read_model(path)?;
                let model = Model::from_file(&file)?;
                CoilModel::Vsh(Box::new((model, file)))
            }
            ModelKind::Geometry => CoilModel::Geometry(Box::new(io::read_geometry(path)?)),
        })
    }

    /// A VSH model with its file record.
    pub fn from_vsh(model: Model, file: ModelFile) -> CoilModel {
        CoilModel::Vsh(Box::new((model, file)))
    }

    /// The model as the fits use it.
    pub fn field(&self) -> &dyn CoilField {
        match self {
            CoilModel::Vsh(b) => &b.0,
            CoilModel::Geometry(g) => &g.model,
        }
    }

    /// The VSH model's file record, if it is one.
    pub fn vsh_file(&self) -> Option<&ModelFile> {
        match self {
            CoilModel::Vsh(b) => Some(&b.1),
            CoilModel::Geometry(_) => None,
        }
    }

    /// The geometric model, if it is one.
    pub fn geometric(&self) -> Option<&GeometricModel> {
        match self {
            CoilModel::Vsh(_) => None,
            CoilModel::Geometry(g) => Some(&g.model),
        }
    }
}
