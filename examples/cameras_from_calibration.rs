//! Build cameras from a calibration file, project a world point and back-project a pixel.
//!
//! ```text
//! cargo run --example cameras_from_calibration                 # CityStreet's built-in calibration
//! cargo run --example cameras_from_calibration -- View_001.xml # a PETS2009 Tsai XML file
//! ```

use nalgebra::{Point2, Point3};
use sslcounter_geometry::{calib, Camera, Rejection};

fn main() -> anyhow::Result<()> {
    let cameras: Vec<Camera> = match std::env::args().nth(1) {
        // PETS2009 calibrations are in millimetres.
        Some(path) => vec![calib::tsai_file(std::path::Path::new(&path), 1e-3)?],
        None => calib::citystreet()?.to_vec(),
    };
    // A head 1.75 m above the ground, in front of the first camera.
    let first = &cameras[0];
    let ray = first.pixel_to_ray(Point2::new(first.width as f64 / 2.0, first.height as f64 * 0.6));
    let t = (1.75 - ray.origin.z) / ray.direction.z;
    let head: Point3<f64> = ray.at(t.abs());
    println!("head at ({:.2}, {:.2}, {:.2}) m", head.x, head.y, head.z);
    for (i, cam) in cameras.iter().enumerate() {
        let c = cam.pose.centre();
        print!("camera {i}: {}x{} at ({:.1}, {:.1}, {:.1}) m: ", cam.width, cam.height, c.x, c.y, c.z);
        match cam.project(&head) {
            Ok(px) => {
                let back = cam
                    .project(&cam.pixel_to_ray(px).at((head - c).norm()))
                    .map_err(|r| anyhow::anyhow!("{r:?}"))?;
                println!("pixel ({:.1}, {:.1}), round trip {:.1e} px", px.x, px.y, (back - px).norm());
            }
            Err(Rejection::OutsideImage { pixel }) => {
                println!("outside the image at ({:.0}, {:.0})", pixel.x, pixel.y)
            }
            Err(why) => println!("not visible: {why:?}"),
        }
    }
    Ok(())
}
