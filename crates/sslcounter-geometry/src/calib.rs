//! Cameras from the calibration forms that the benchmarks ship.
//!
//! - [`opencv`]: a 3x3 `K`, OpenCV distortion coefficients and a Rodrigues `rvec` / `tvec`.
//! - [`cvcs_json`] / [`cvcs_file`]: CVCS `json_paras/<cam>.json` (normalised `cameraMatrix`,
//!   `distCoeffs`, `rvec`, `tvec`).
//! - [`k_rt`] and [`citystreet`]: a 3x3 `K` with a 3x4 `[R|t]` (CityStreet, as its peer loaders
//!   hard-code it), including the re-framing to this project's z-up metric world.
//! - [`tsai`] / [`tsai_file`]: Tsai parameters in PETS2009's XML.
//! - [`opencv_storage`]: OpenCV FileStorage files (XML or YAML, [`crate::filestorage`]) with
//!   `camera_matrix`, `distortion_coefficients`, `rvec` and `tvec`, as in the MVDet layout.
//!
//! Every constructor validates (finite numbers, positive focal lengths, a proper rotation) and
//! names the file and field on error.

use std::path::Path;

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::camera::Camera;
use crate::distortion::Distortion;
use crate::error::GeometryError;
use crate::intrinsics::Intrinsics;
use crate::pose::Pose;

/// An OpenCV-style camera: `k` is the 3x3 camera matrix, `dist` `[k1, k2, p1, p2(, k3)]`,
/// `rvec` / `tvec` world-to-camera (Rodrigues, world units). `unit` scales world units to metres
/// (1.0 for metres, 0.001 for millimetres).
pub fn opencv(
    k: &Matrix3<f64>,
    dist: &[f64],
    rvec: [f64; 3],
    tvec: [f64; 3],
    width: u32,
    height: u32,
    unit: f64,
) -> Result<Camera, GeometryError> {
    let intrinsics = Intrinsics::from_matrix(k)?;
    let distortion = Distortion::from_opencv(dist)?;
    let t = Vector3::from(tvec) * unit;
    let pose = Pose::from_rodrigues(rvec, [t.x, t.y, t.z])?;
    Camera::new(intrinsics, distortion, pose, width, height)
}

/// A camera from a `K` and a 3x4 world-to-camera `[R|t]` (rows), with optional OpenCV distortion.
///
/// `reframe` converts the calibration's world frame to the project's: a proper rotation `A` with
/// `p_calib = A p_project` (for CityStreet, 180 degrees about x, see [`citystreet`]); `unit`
/// scales the calibration's world units to metres.
pub fn k_rt(
    k: &Matrix3<f64>,
    dist: &[f64],
    rt: &[[f64; 4]; 3],
    width: u32,
    height: u32,
    unit: f64,
    reframe: &Matrix3<f64>,
) -> Result<Camera, GeometryError> {
    let intrinsics = Intrinsics::from_matrix(k)?;
    let distortion = Distortion::from_opencv(dist)?;
    let r = Matrix3::from_fn(|i, j| rt[i][j]);
    let t = Vector3::new(rt[0][3], rt[1][3], rt[2][3]);
    let pose = Pose::new(r, t)?.reframed(reframe, &Vector3::zeros(), unit)?;
    Camera::new(intrinsics, distortion, pose, width, height)
}

/// CityStreet's three cameras (camera1, camera3, camera4) at 2704x1520, as the CountFormer loader
/// hard-codes them (REFERENCE.md section 4), in this project's world frame: metres, z up.
///
/// The calibration's world is in millimetres with height along negative z; the project frame is
/// obtained by a 180-degree rotation about x (a proper rotation, not a lone sign flip), so
/// `p_project = (x, -y, -z) / 1000`. The distortion is the approximate OpenCV radial form the peer
/// loader uses.
pub fn citystreet() -> Result<[Camera; 3], GeometryError> {
    const K: [(f64, f64, f64, f64); 3] = [
        (1243.40, 1248.90, 1384.55, 747.846),
        (1258.19, 1259.89, 1292.54, 770.518),
        (1255.90, 1257.20, 1374.10, 785.715),
    ];
    const DIST: [(f64, f64); 3] = [(-0.2090, 0.0382), (-0.23978, 0.05902), (-0.2489, 0.07148)];
    const RT: [[[f64; 4]; 3]; 3] = [
        [
            [-0.0361536, 0.9959632, -0.0821594, 1275.94012],
            [-0.3425147, 0.0648843, 0.9372693, 226.524738],
            [0.9388166, 0.0620265, 0.3387863, 24230.2403],
        ],
        [
            [-0.9973069, 0.0632475, 0.0371315, 9680.47674],
            [0.0243990, -0.1913277, 0.9812229, 2273.39720],
            [0.0691642, 0.9794863, 0.1892692, 31436.7631],
        ],
        [
            [0.9954550, 0.0757878, -0.0576673, 3309.55016],
            [0.0167508, 0.4567563, 0.8894342, -4603.90351],
            [0.0937482, -0.8863577, 0.4534108, 29264.1938],
        ],
    ];
    let flip = citystreet_reframe();
    let make = |i: usize| -> Result<Camera, GeometryError> {
        let (fx, fy, cx, cy) = K[i];
        let k = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
        k_rt(&k, &[DIST[i].0, DIST[i].1, 0.0, 0.0, 0.0], &RT[i], 2704, 1520, 1e-3, &flip)
            .map_err(|e| e.in_file(format!("citystreet camera {}", [1, 3, 4][i]), ""))
    };
    Ok([make(0)?, make(1)?, make(2)?])
}

/// The rotation taking the project's z-up frame to CityStreet's calibration frame (and back: it
/// is its own inverse): 180 degrees about x.
pub fn citystreet_reframe() -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI).matrix()
}

/// A camera from a CVCS `json_paras` object.
///
/// `cameraMatrix` is normalised by the image size (fx, cx times `width`; fy, cy times `height`),
/// given either as a nested 3x3 list or 9 values; `distCoeffs` has 4 or 5 OpenCV values; `rvec`
/// and `tvec` are world-to-camera. `unit` scales world units to metres. `source` names the file in
/// errors.
pub fn cvcs_json(
    value: &serde_json::Value,
    width: u32,
    height: u32,
    unit: f64,
    source: &Path,
) -> Result<Camera, GeometryError> {
    let err = |field: &str, detail: String| GeometryError::Calibration {
        path: source.to_path_buf(),
        field: field.to_string(),
        detail,
    };
    let numbers = |field: &str| -> Result<Vec<f64>, GeometryError> {
        let v = value.get(field).ok_or_else(|| err(field, "missing".into()))?;
        flatten_numbers(v).ok_or_else(|| err(field, "expected a list of numbers".into()))
    };
    let m = numbers("cameraMatrix")?;
    if m.len() != 9 {
        return Err(err("cameraMatrix", format!("expected 9 values, got {}", m.len())));
    }
    let (w, h) = (width as f64, height as f64);
    let k = Matrix3::new(m[0] * w, m[1] * w, m[2] * w, m[3], m[4] * h, m[5] * h, m[6], m[7], m[8]);
    let dist = numbers("distCoeffs")?;
    let three = |field: &str| -> Result<[f64; 3], GeometryError> {
        let v = numbers(field)?;
        <[f64; 3]>::try_from(v.as_slice())
            .map_err(|_| err(field, format!("expected 3 values, got {}", v.len())))
    };
    let (rvec, tvec) = (three("rvec")?, three("tvec")?);
    opencv(&k, &dist, rvec, tvec, width, height, unit).map_err(|e| e.in_file(source, ""))
}

/// Reads a CVCS `json_paras/<cam>.json` file (see [`cvcs_json`]).
pub fn cvcs_file(path: &Path, width: u32, height: u32, unit: f64) -> Result<Camera, GeometryError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| GeometryError::Io { path: path.to_path_buf(), source })?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| GeometryError::Calibration {
        path: path.to_path_buf(),
        field: "json".into(),
        detail: e.to_string(),
    })?;
    cvcs_json(&value, width, height, unit, path)
}

fn flatten_numbers(v: &serde_json::Value) -> Option<Vec<f64>> {
    match v {
        serde_json::Value::Number(n) => n.as_f64().map(|x| vec![x]),
        serde_json::Value::Array(items) => {
            let mut out = Vec::new();
            for item in items {
                out.extend(flatten_numbers(item)?);
            }
            Some(out)
        }
        _ => None,
    }
}

/// A camera from OpenCV FileStorage calibration files as the MVDet layout (Wildtrack,
/// MultiviewX) stores them: `camera_matrix` (3x3) and `distortion_coefficients` (`k1 k2 p1 p2
/// k3`; optional, absent means none; coefficients past the fifth must be zero) in `intrinsic`,
/// `rvec` (Rodrigues) and `tvec` (world-to-camera, world units) in `extrinsic`. `unit` scales
/// world units to metres (Wildtrack: centimetres, 0.01; MultiviewX: metres, 1.0). Errors name
/// the file and the node.
pub fn opencv_storage(
    intrinsic: &crate::filestorage::FileStorage,
    extrinsic: &crate::filestorage::FileStorage,
    width: u32,
    height: u32,
    unit: f64,
) -> Result<Camera, GeometryError> {
    let in_file = |fs: &crate::filestorage::FileStorage, node: &str, e: GeometryError| match e {
        GeometryError::Calibration { .. } | GeometryError::Io { .. } => e,
        other => GeometryError::Calibration {
            path: fs.path().to_path_buf(),
            field: node.to_string(),
            detail: other.to_string(),
        },
    };
    let k = intrinsic.matrix("camera_matrix", 3, 3)?;
    let k = Matrix3::from_row_slice(&k);
    let intrinsics = Intrinsics::from_matrix(&k).map_err(|e| in_file(intrinsic, "camera_matrix", e))?;
    let mut dist = match intrinsic.get("distortion_coefficients") {
        None => Vec::new(),
        Some(_) => intrinsic.numbers("distortion_coefficients")?,
    };
    if dist.len() > 5 {
        if dist[5..].iter().any(|&v| v != 0.0) {
            return Err(GeometryError::Calibration {
                path: intrinsic.path().to_path_buf(),
                field: "distortion_coefficients".into(),
                detail: format!(
                    "{} coefficients with a non-zero one past the fifth; only k1 k2 p1 p2 k3 are modelled",
                    dist.len()
                ),
            });
        }
        dist.truncate(5);
    }
    let distortion =
        Distortion::from_opencv(&dist).map_err(|e| in_file(intrinsic, "distortion_coefficients", e))?;
    let three = |node: &str| -> Result<[f64; 3], GeometryError> {
        let v = extrinsic.matrix(node, 3, 1)?;
        Ok([v[0], v[1], v[2]])
    };
    let (rvec, tvec) = (three("rvec")?, three("tvec")?);
    let pose = Pose::from_rodrigues(rvec, [tvec[0] * unit, tvec[1] * unit, tvec[2] * unit])
        .map_err(|e| in_file(extrinsic, "rvec / tvec", e))?;
    Camera::new(intrinsics, distortion, pose, width, height).map_err(|e| in_file(intrinsic, "camera", e))
}

/// Tsai's camera parameters, as PETS2009's XML lists them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TsaiParameters {
    /// Image width, pixels (`Geometry.width`).
    pub width: u32,
    /// Image height, pixels (`Geometry.height`).
    pub height: u32,
    /// Sensor elements along x (`Geometry.ncx`).
    pub ncx: f64,
    /// Frame-grabber pixels along x (`Geometry.nfx`).
    pub nfx: f64,
    /// Sensor element size along x, mm (`Geometry.dx`).
    pub dx: f64,
    /// Sensor element size along y, mm (`Geometry.dy`).
    pub dy: f64,
    /// Effective pixel size along x, mm (`Geometry.dpx`).
    pub dpx: f64,
    /// Effective pixel size along y, mm (`Geometry.dpy`).
    pub dpy: f64,
    /// Focal length, mm (`Intrinsic.focal`).
    pub focal: f64,
    /// Radial distortion, 1/mm^2 (`Intrinsic.kappa1`).
    pub kappa1: f64,
    /// Principal point x, pixels (`Intrinsic.cx`).
    pub cx: f64,
    /// Principal point y, pixels (`Intrinsic.cy`).
    pub cy: f64,
    /// Horizontal scale factor (`Intrinsic.sx`).
    pub sx: f64,
    /// Translation, world units (`Extrinsic.tx/ty/tz`).
    pub t: [f64; 3],
    /// Rotation angles, radians (`Extrinsic.rx/ry/rz`).
    pub r: [f64; 3],
}

/// A camera from Tsai parameters. `unit` scales world units to metres (PETS2009: millimetres,
/// 0.001).
///
/// Tsai's model: `p_cam = R p_world + T` with `R = Rz(rz) Ry(ry) Rx(rx)`; undistorted sensor
/// coordinates `X_u = f x / z`; distorted `X_d` with `X_u = X_d (1 + kappa1 |X_d|^2)` (mm); pixels
/// `u = sx X_d / dpx + cx`, `v = Y_d / dpy + cy`. In normalised coordinates this is
/// `fx = sx f / dpx`, `fy = f / dpy` and [`Distortion::Division`] with `kappa = kappa1 f^2`.
pub fn tsai(p: &TsaiParameters, unit: f64) -> Result<Camera, GeometryError> {
    let intrinsics = Intrinsics::new(p.sx * p.focal / p.dpx, p.focal / p.dpy, p.cx, p.cy)?;
    let distortion = Distortion::Division { kappa: p.kappa1 * p.focal * p.focal };
    let [rx, ry, rz] = p.r;
    let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), rz)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), ry)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), rx);
    let pose = Pose::new(*rotation.matrix(), Vector3::from(p.t) * unit)?;
    Camera::new(intrinsics, distortion, pose, p.width, p.height)
}

/// Parses PETS2009's Tsai XML (`<Geometry width height ncx nfx dx dy dpx dpy>`,
/// `<Intrinsic focal kappa1 cx cy sx>`, `<Extrinsic tx ty tz rx ry rz>`, anywhere in the document)
/// into parameters. `source` names the file in errors.
pub fn parse_tsai_xml(text: &str, source: &Path) -> Result<TsaiParameters, GeometryError> {
    let err = |field: String, detail: String| GeometryError::Calibration {
        path: source.to_path_buf(),
        field,
        detail,
    };
    let doc = roxmltree::Document::parse(text).map_err(|e| err("xml".into(), e.to_string()))?;
    let element = |tag: &str| {
        doc.descendants()
            .find(|n| n.is_element() && n.tag_name().name().eq_ignore_ascii_case(tag))
            .ok_or_else(|| err(tag.to_string(), "element is missing".into()))
    };
    let (geometry, intrinsic, extrinsic) =
        (element("Geometry")?, element("Intrinsic")?, element("Extrinsic")?);
    let attr = |node: roxmltree::Node, tag: &str, name: &str| -> Result<f64, GeometryError> {
        let field = format!("{tag}.{name}");
        let raw = node.attribute(name).ok_or_else(|| err(field.clone(), "attribute is missing".into()))?;
        let value: f64 =
            raw.trim().parse().map_err(|_| err(field.clone(), format!("`{raw}` is not a number")))?;
        if value.is_finite() {
            Ok(value)
        } else {
            Err(err(field, format!("must be finite, got {raw}")))
        }
    };
    let size = |name: &str| -> Result<u32, GeometryError> {
        let v = attr(geometry, "Geometry", name)?;
        if v >= 1.0 && v.fract() == 0.0 && v <= u32::MAX as f64 {
            Ok(v as u32)
        } else {
            Err(err(
                format!("Geometry.{name}"),
                format!("must be a positive whole number of pixels, got {v}"),
            ))
        }
    };
    let g = |n: &str| attr(geometry, "Geometry", n);
    let i = |n: &str| attr(intrinsic, "Intrinsic", n);
    let e = |n: &str| attr(extrinsic, "Extrinsic", n);
    let p = TsaiParameters {
        width: size("width")?,
        height: size("height")?,
        ncx: g("ncx")?,
        nfx: g("nfx")?,
        dx: g("dx")?,
        dy: g("dy")?,
        dpx: g("dpx")?,
        dpy: g("dpy")?,
        focal: i("focal")?,
        kappa1: i("kappa1")?,
        cx: i("cx")?,
        cy: i("cy")?,
        sx: i("sx")?,
        t: [e("tx")?, e("ty")?, e("tz")?],
        r: [e("rx")?, e("ry")?, e("rz")?],
    };
    for (field, v) in [
        ("Geometry.dpx", p.dpx),
        ("Geometry.dpy", p.dpy),
        ("Intrinsic.focal", p.focal),
        ("Intrinsic.sx", p.sx),
    ] {
        if !(v > 0.0) {
            return Err(err(field.into(), format!("must be positive, got {v}")));
        }
    }
    Ok(p)
}

/// Reads a PETS2009 Tsai XML calibration file into a camera (world units scaled by `unit`).
pub fn tsai_file(path: &Path, unit: f64) -> Result<Camera, GeometryError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| GeometryError::Io { path: path.to_path_buf(), source })?;
    let params = parse_tsai_xml(&text, path)?;
    tsai(&params, unit).map_err(|e| e.in_file(path, ""))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use nalgebra::{Point2, Point3};

    /// A PETS2009-like calibration (View_001's published values, rounded).
    const PETS_XML: &str = r#"<?xml version="1.0" encoding="UTF-8" standalone="no" ?>
<Camera name="View_001">
  <Geometry width="768" height="576" ncx="576" nfx="576" dx="0.00807" dy="0.00806" dpx="0.00807" dpy="0.00806"/>
  <Intrinsic focal="5.56" kappa1="0.005" cx="324.36" cy="282.73" sx="1.0"/>
  <Extrinsic tx="-4.54" ty="26.51" tz="17636.97" rx="1.90" ry="-0.52" rz="-2.15"/>
</Camera>"#;

    #[test]
    fn tsai_xml_loads_and_round_trips() {
        let cam = tsai(&parse_tsai_xml(PETS_XML, Path::new("View_001.xml")).unwrap(), 1e-3).unwrap();
        assert_eq!(cam.size(), (768, 576));
        assert!(matches!(cam.distortion, Distortion::Division { .. }));
        for px in [Point2::new(10.0, 20.0), Point2::new(700.0, 550.0), Point2::new(384.0, 288.0)] {
            let ray = cam.pixel_to_ray(px);
            let back = cam.project(&ray.at(15.0)).unwrap();
            assert!((back - px).norm() < 1e-6, "{px} -> {back}");
        }
    }

    #[test]
    fn malformed_tsai_xml_names_the_field() {
        let missing = PETS_XML.replace(r#"kappa1="0.005" "#, "");
        let err = parse_tsai_xml(&missing, Path::new("View_002.xml")).unwrap_err().to_string();
        assert!(err.contains("View_002.xml") && err.contains("Intrinsic.kappa1"), "{err}");
        let not_number = PETS_XML.replace(r#"focal="5.56""#, r#"focal="abc""#);
        let err = parse_tsai_xml(&not_number, Path::new("v.xml")).unwrap_err().to_string();
        assert!(err.contains("Intrinsic.focal") && err.contains("not a number"), "{err}");
        let truncated = &PETS_XML[..PETS_XML.len() / 2];
        let err = parse_tsai_xml(truncated, Path::new("v.xml")).unwrap_err().to_string();
        assert!(err.contains("v.xml: xml"), "{err}");
        let nan = PETS_XML.replace(r#"tz="17636.97""#, r#"tz="NaN""#);
        let err = parse_tsai_xml(&nan, Path::new("v.xml")).unwrap_err().to_string();
        assert!(err.contains("Extrinsic.tz") && err.contains("finite"), "{err}");
        let no_extrinsic = PETS_XML.replace("Extrinsic", "Other");
        let err = parse_tsai_xml(&no_extrinsic, Path::new("v.xml")).unwrap_err().to_string();
        assert!(err.contains("Extrinsic: element is missing"), "{err}");
    }

    #[test]
    fn tsai_file_reports_io_errors_with_the_path() {
        let err = tsai_file(Path::new("/nonexistent/View_009.xml"), 1e-3).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/View_009.xml"), "{err}");
    }

    #[test]
    fn citystreet_calibration_loads_and_round_trips() {
        let cams = citystreet().unwrap();
        for cam in &cams {
            // Cameras stand well above the ground in the z-up frame.
            let c = cam.pose.centre();
            assert!(c.z > 3.0 && c.z < 40.0, "camera height {}", c.z);
            for px in [
                Point2::new(0.0, 0.0),
                Point2::new(2703.0, 1519.0),
                Point2::new(1350.0, 760.0),
                Point2::new(100.0, 1400.0),
            ] {
                let ray = cam.pixel_to_ray(px);
                for depth in [5.0, 30.0] {
                    let back = cam.project(&ray.at(depth)).unwrap();
                    assert!((back - px).norm() < 1e-6, "{px} -> {back}");
                }
            }
        }
        // The views overlap: a head-height point near the middle of camera 1's view is seen by
        // every camera whose rays reach it.
        let ray = cams[0].pixel_to_ray(Point2::new(1352.0, 900.0));
        let t = (1.7 - ray.origin.z) / ray.direction.z;
        assert!(t > 0.0, "camera 1 looks down");
        let head = ray.at(t);
        let seen = cams.iter().filter(|c| c.project(&head).is_ok()).count();
        assert!(seen >= 2, "a central head is seen by {seen} views");
    }

    #[test]
    fn cvcs_json_reads_normalised_matrix() {
        let value = serde_json::json!({
            "cameraMatrix": [[0.5, 0.0, 0.5], [0.0, 0.9, 0.5], [0.0, 0.0, 1.0]],
            "distCoeffs": [-0.1, 0.01, 0.0, 0.0, 0.0],
            "rvec": [1.9, 0.1, -0.2],
            "tvec": [1.0, 2.0, 30.0],
            "image_info": []
        });
        let cam = cvcs_json(&value, 1920, 1080, 1.0, Path::new("cam1.json")).unwrap();
        assert!((cam.intrinsics.fx - 960.0).abs() < 1e-9 && (cam.intrinsics.cy - 540.0).abs() < 1e-9);
        let mut bad = value.clone();
        bad["rvec"] = serde_json::json!([1.0, 2.0]);
        let err = cvcs_json(&bad, 1920, 1080, 1.0, Path::new("cam1.json")).unwrap_err().to_string();
        assert!(err.contains("cam1.json: rvec: expected 3 values"), "{err}");
        let mut nan = value;
        nan["cameraMatrix"] = serde_json::json!([[f64::NAN, 0.0, 0.5], [0.0, 0.9, 0.5], [0.0, 0.0, 1.0]]);
        let err = cvcs_json(&nan, 1920, 1080, 1.0, Path::new("cam1.json")).unwrap_err().to_string();
        assert!(err.contains("cam1.json"), "{err}");
    }

    #[test]
    fn non_orthonormal_rotation_in_k_rt_is_an_error() {
        let k = Matrix3::new(100.0, 0.0, 50.0, 0.0, 100.0, 50.0, 0.0, 0.0, 1.0);
        let rt = [[1.0, 0.2, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 10.0]];
        let err = k_rt(&k, &[], &rt, 100, 100, 1.0, &Matrix3::identity()).unwrap_err().to_string();
        assert!(err.contains("pose.rotation is not a proper rotation"), "{err}");
    }

    #[test]
    fn nan_focal_length_is_an_error() {
        let k = Matrix3::new(f64::NAN, 0.0, 50.0, 0.0, 100.0, 50.0, 0.0, 0.0, 1.0);
        let err = opencv(&k, &[], [0.0; 3], [0.0, 0.0, 5.0], 100, 100, 1.0).unwrap_err().to_string();
        assert!(err.contains("intrinsics.fx must be finite"), "{err}");
        let _ = Point3::<f64>::origin();
    }

    #[test]
    fn opencv_storage_files_make_a_camera_in_metres() {
        use crate::filestorage::FileStorage;
        let intr = |dist: &str| {
            format!(
                "<?xml version=\"1.0\"?>\n<opencv_storage>\n<camera_matrix type_id=\"opencv-matrix\"><rows>3</rows><cols>3</cols><dt>d</dt><data>1000. 0. 959.5 0. 1000. 539.5 0. 0. 1.</data></camera_matrix>\n<distortion_coefficients type_id=\"opencv-matrix\"><rows>1</rows><cols>8</cols><dt>d</dt><data>{dist}</data></distortion_coefficients>\n</opencv_storage>\n"
            )
        };
        let p = Path::new("intr_CVLab1.xml");
        let i = FileStorage::parse(&intr("-0.1 0.01 0 0 0 0 0 0"), p).unwrap();
        // Wildtrack-like: plain lists, centimetres.
        let e = FileStorage::parse(
            "<?xml version=\"1.0\"?>\n<opencv_storage>\n<rvec>0 0 0</rvec>\n<tvec>0 0 1000</tvec>\n</opencv_storage>\n",
            Path::new("extr_CVLab1.xml"),
        )
        .unwrap();
        let cam = opencv_storage(&i, &e, 1920, 1080, 0.01).unwrap();
        assert!((cam.pose.centre() - Point3::new(0.0, 0.0, -10.0)).norm() < 1e-12);
        assert_eq!(
            cam.distortion,
            Distortion::RadialTangential { k1: -0.1, k2: 0.01, p1: 0.0, p2: 0.0, k3: 0.0 }
        );
        let px = cam.project(&Point3::new(0.0, 0.0, 0.0)).unwrap();
        assert!((px - Point2::new(959.5, 539.5)).norm() < 1e-9);
        // A rational coefficient that is not zero, a bad K and a missing node are named.
        let rational = FileStorage::parse(&intr("-0.1 0.01 0 0 0 0.5 0 0"), p).unwrap();
        let err = opencv_storage(&rational, &e, 1920, 1080, 0.01).unwrap_err().to_string();
        assert!(err.contains("intr_CVLab1.xml: distortion_coefficients: 8 coefficients"), "{err}");
        let skewed =
            FileStorage::parse(&intr("0 0 0 0 0 0 0 0").replace("0. 0. 1.</data>", "0. 1. 1.</data>"), p)
                .unwrap();
        let err = opencv_storage(&skewed, &e, 1920, 1080, 0.01).unwrap_err().to_string();
        assert!(err.contains("intr_CVLab1.xml: camera_matrix") && err.contains("K[2][1]"), "{err}");
        let err = opencv_storage(&i, &i, 1920, 1080, 0.01).unwrap_err().to_string();
        assert!(err.contains("intr_CVLab1.xml: rvec: node is missing"), "{err}");
    }
}
