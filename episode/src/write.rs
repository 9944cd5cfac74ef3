//! Writing an episode in the layout of the crate documentation: [`EpisodeWriter::create`]
//! makes the image datasets (gzip, one frame per chunk), [`EpisodeWriter::write_frame`]
//! writes the frames as they come, [`EpisodeWriter::finish`] the series, the `/world` group
//! and the root attributes, then flushes and closes the file.

use std::path::{Path, PathBuf};

use hdf5::types::VarLenUnicode;

use crate::{
    ACTION, ARM_BASES, CAMERA_CONVENTION, GZIP_LEVEL, QPOS, QVEL, TIME_CONVENTION, image_dataset,
    world_camera,
};

/// Writing an episode failed: `what` was being done, naming the file.
#[derive(Debug, thiserror::Error)]
#[error("{what}")]
pub struct WriteError {
    /// What was being done, naming the path.
    pub what: String,
    /// The HDF5 library's error.
    #[source]
    pub source: hdf5::Error,
}

/// One camera's ground truth over the episode (T rows each).
#[derive(Debug, Clone, Copy)]
pub struct CameraSeries<'a> {
    /// cam_xpos, 3 a step.
    pub position: &'a [f64],
    /// cam_xmat, row-major, 9 a step.
    pub xmat: &'a [f64],
    /// The OpenCV camera's pose, 7 a step (position, quaternion wxyz).
    pub world_from_camera: &'a [f64],
    /// K for the frame size.
    pub intrinsics: [[f64; 3]; 3],
    /// The vertical field of view, degrees.
    pub fovy_deg: f64,
    /// The boxed object's 2D box, 4 a step (NaN: unseen).
    pub boxes: &'a [f64],
}

/// Everything but the frames, T rows each (D = 14 values a row for qpos, qvel and action).
#[derive(Debug, Clone, Copy)]
pub struct WorldSeries<'a> {
    /// Joint positions.
    pub qpos: &'a [f64],
    /// Joint velocities.
    pub qvel: &'a [f64],
    /// The commanded actions.
    pub action: &'a [f64],
    /// One per camera, in the order of [`EpisodeWriter::create`]'s names.
    pub cameras: &'a [CameraSeries<'a>],
    /// The body whose boxes `/world/boxes` holds, if any.
    pub boxed_object: Option<&'a str>,
    /// Left and right arm bases: position, quaternion wxyz.
    pub arm_bases: [[f64; 7]; 2],
    /// Per object body: its poses, 7 a step.
    pub objects: &'a [(String, Vec<f64>)],
    /// Left, right finger contacts, 2 a step.
    pub contacts: &'a [u8],
}

/// The root attributes the writer does not know by itself.
#[derive(Debug, Clone, Copy)]
pub struct Attributes<'a> {
    /// The task's name.
    pub task: &'a str,
    /// The seed.
    pub seed: u64,
    /// Fewer steps were written than the demonstration had.
    pub truncated: bool,
    /// Control steps of the whole demonstration.
    pub demo_steps: u64,
    /// The control period, s.
    pub control_period_s: f64,
    /// The MuJoCo version.
    pub mujoco: &'a str,
    /// The gym-aloha version.
    pub gym_aloha: &'a str,
    /// SHA-256 of the scene assets.
    pub assets_sha256: &'a str,
}

/// An episode being written.
#[derive(Debug)]
pub struct EpisodeWriter {
    file: hdf5::File,
    path: PathBuf,
    names: Vec<String>,
    images: Vec<hdf5::Dataset>,
    len: usize,
    height: usize,
    width: usize,
}

fn h5(what: impl FnOnce() -> String) -> impl FnOnce(hdf5::Error) -> WriteError {
    move |source| WriteError {
        what: what(),
        source,
    }
}

impl EpisodeWriter {
    /// Creates the file at `path` (replacing one there) with an image dataset
    /// `[len, height, width, 3]` per camera named.
    pub fn create(
        path: &Path,
        cameras: &[&str],
        len: usize,
        height: usize,
        width: usize,
    ) -> Result<Self, WriteError> {
        let file =
            hdf5::File::create(path).map_err(h5(|| format!("cannot create {}", path.display())))?;
        let mut images = Vec::with_capacity(cameras.len());
        for name in cameras {
            let dataset = image_dataset(name);
            let ds = file
                .new_dataset::<u8>()
                .shape([len, height, width, 3])
                .chunk([1, height, width, 3])
                .deflate(GZIP_LEVEL)
                .create(dataset.as_str())
                .map_err(h5(|| {
                    format!("{}: cannot create /{dataset}", path.display())
                }))?;
            images.push(ds);
        }
        Ok(Self {
            file,
            path: path.to_owned(),
            names: cameras.iter().map(|c| c.to_string()).collect(),
            images,
            len,
            height,
            width,
        })
    }

    fn err(&self, what: &str) -> impl FnOnce(hdf5::Error) -> WriteError {
        let what = format!("{}: {what}", self.path.display());
        h5(move || what)
    }

    /// Writes camera `camera`'s frame at step `t` (H×W×3 bytes, HWC RGB).
    pub fn write_frame(&self, camera: usize, t: usize, rgb: &[u8]) -> Result<(), WriteError> {
        let name = self.names.get(camera).map_or("?", String::as_str);
        let what = format!("cannot write frame {t} of {name}");
        let (Some(ds), true) = (self.images.get(camera), t < self.len) else {
            let why = format!(
                "camera {camera} of {}, step {t} of {}",
                self.names.len(),
                self.len
            );
            return Err(self.err(&what)(hdf5::Error::Internal(why)));
        };
        let view = ndarray::ArrayView4::from_shape((1, self.height, self.width, 3), rgb)
            .map_err(|e| self.err(&what)(hdf5::Error::Internal(format!("frame shape: {e}"))))?;
        ds.write_slice(view, (t..t + 1, .., .., ..))
            .map_err(self.err(&what))
    }

    /// Writes the series, the `/world` group and the root attributes, and closes the file.
    pub fn finish(self, s: &WorldSeries<'_>, a: &Attributes<'_>) -> Result<(), WriteError> {
        let Self {
            file,
            path,
            names,
            images,
            len,
            ..
        } = self;
        // The frames are written: the image datasets close before the rest is written.
        drop(images);
        let err = |what: &str| {
            let what = format!("{}: {what}", path.display());
            h5(move || what)
        };
        write_series(&file, &names, len, s).map_err(err("cannot write the episode's series"))?;
        write_attributes(&file, a).map_err(err("cannot write the episode's attributes"))?;
        file.flush().map_err(err("cannot flush"))?;
        file.close().map_err(err("cannot close"))
    }
}

fn write_series(
    file: &hdf5::File,
    names: &[String],
    t_len: usize,
    s: &WorldSeries<'_>,
) -> hdf5::Result<()> {
    let f64s = |name: &str, shape: &[usize], data: &[f64]| -> hdf5::Result<()> {
        file.new_dataset::<f64>()
            .shape(shape)
            .create(name)?
            .write_raw(data)
    };
    let joints = 2 * 7;
    f64s(QPOS, &[t_len, joints], s.qpos)?;
    f64s(QVEL, &[t_len, joints], s.qvel)?;
    f64s(ACTION, &[t_len, joints], s.action)?;
    if s.cameras.len() != names.len() {
        return Err(hdf5::Error::Internal(format!(
            "{} camera series for {} cameras",
            s.cameras.len(),
            names.len()
        )));
    }
    for (name, c) in names.iter().zip(s.cameras) {
        let g = world_camera(name);
        f64s(&format!("{g}/position"), &[t_len, 3], c.position)?;
        f64s(&format!("{g}/xmat"), &[t_len, 9], c.xmat)?;
        f64s(
            &format!("{g}/world_from_camera"),
            &[t_len, 7],
            c.world_from_camera,
        )?;
        f64s(
            &format!("{g}/intrinsics"),
            &[3, 3],
            c.intrinsics.as_flattened(),
        )?;
        file.group(&g)?
            .new_attr::<f64>()
            .create("fovy_deg")?
            .write_scalar(&c.fovy_deg)?;
        f64s(&format!("world/boxes/{name}"), &[t_len, 4], c.boxes)?;
    }
    if let Some(body) = s.boxed_object {
        file.group("world/boxes")?
            .new_attr::<VarLenUnicode>()
            .create("object")?
            .write_scalar(&unicode(body)?)?;
    }
    f64s(ARM_BASES, &[2, 7], s.arm_bases.as_flattened())?;
    for (body, poses) in s.objects {
        f64s(&format!("world/objects/{body}"), &[t_len, 7], poses)?;
    }
    file.new_dataset::<u8>()
        .shape([t_len, 2])
        .create("world/contacts")?
        .write_raw(s.contacts)?;
    Ok(())
}

fn write_attributes(file: &hdf5::File, a: &Attributes<'_>) -> hdf5::Result<()> {
    for (name, value) in [
        ("task", a.task),
        ("mujoco", a.mujoco),
        ("gym_aloha", a.gym_aloha),
        ("assets_sha256", a.assets_sha256),
        ("camera_convention", CAMERA_CONVENTION),
        ("time_convention", TIME_CONVENTION),
    ] {
        file.new_attr::<VarLenUnicode>()
            .create(name)?
            .write_scalar(&unicode(value)?)?;
    }
    file.new_attr::<u64>()
        .create("seed")?
        .write_scalar(&a.seed)?;
    // ALOHA's simulated episodes carry `sim`; h5py reads this as numpy's True.
    file.new_attr::<bool>().create("sim")?.write_scalar(&true)?;
    file.new_attr::<bool>()
        .create("truncated")?
        .write_scalar(&a.truncated)?;
    file.new_attr::<u64>()
        .create("demo_steps")?
        .write_scalar(&a.demo_steps)?;
    file.new_attr::<f64>()
        .create("control_period_s")?
        .write_scalar(&a.control_period_s)?;
    Ok(())
}

fn unicode(s: &str) -> hdf5::Result<VarLenUnicode> {
    s.parse::<VarLenUnicode>()
        .map_err(|e| hdf5::Error::Internal(format!("attribute text {s:?}: {e}")))
}
