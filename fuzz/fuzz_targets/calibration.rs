//! Every calibration importer `PUT /v1/rigs` offers (native JSON, anipose and
//! Pose2Sim TOML, Qualisys XML, OpenCV/EasyMocap YAML, CMU Panoptic JSON), then
//! the camera model built from what they return.
#![no_main]

use libfuzzer_sys::fuzz_target;
use upose3d::calib::{import, CalibFormat};
use upose3d::camera::cameras_from_specs;

fuzz_target!(|data: &[u8]| {
    for format in CalibFormat::ALL {
        if let Ok(specs) = import(format, &[("calibration", data)]) {
            let _ = cameras_from_specs(&specs);
        }
    }
});
