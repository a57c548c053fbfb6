//! What the phone says of its display: `wm size`, `wm density`, and the parts of `dumpsys
//! display` and `dumpsys input` that clients read for the size and rotation (adbutils'
//! `rotation()` takes the first `orientation=N` of `dumpsys display`, the mViewports line;
//! uiautomator2 and Appium read `SurfaceOrientation: N` from `dumpsys input`). The simulated
//! phone is a portrait phone that never rotates: orientation 0.

use super::Phone;

/// The display's id in SurfaceFlinger, as an emulator's first display has it.
const UNIQUE_ID: &str = "local:4619827259835644672";

impl Phone {
    /// `wm size`, `wm density`; setting either is refused (the simulated display is fixed).
    pub(super) fn wm(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let (w, h) = self.size();
        match args
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>()
            .as_slice()
        {
            ["size"] => (format!("Physical size: {w}x{h}\n").into_bytes(), 0),
            ["density"] => (
                format!("Physical density: {}\n", self.density()).into_bytes(),
                0,
            ),
            ["size" | "density", ..] => (
                b"segactl simdevice: the simulated display's size and density are fixed\n".to_vec(),
                1,
            ),
            _ => (
                b"usage: wm size | wm density (the commands the simulated phone serves)\n".to_vec(),
                1,
            ),
        }
    }

    /// `dumpsys display`.
    pub(super) fn dumpsys_display(&self) -> String {
        let (w, h) = self.size();
        let d = self.density();
        format!(
            "DISPLAY MANAGER (dumpsys display)\n  mOnlyCore=false\n  mSafeMode=false\n  \
             mViewports=[DisplayViewport{{type=INTERNAL, valid=true, isActive=true, displayId=0, \
             uniqueId='{UNIQUE_ID}', physicalPort=0, orientation=0, logicalFrame=Rect(0, 0 - {w}, {h}), \
             physicalFrame=Rect(0, 0 - {w}, {h}), deviceWidth={w}, deviceHeight={h}}}]\n\n\
             Display Devices: size=1\n  DisplayDeviceInfo{{\"Built-in Screen\": uniqueId=\"{UNIQUE_ID}\", \
             {w} x {h}, modeId 1, defaultModeId 1, supportedModes [{{id=1, width={w}, height={h}, fps=60.0}}], \
             density {d}, {d}.0 x {d}.0 dpi, touch INTERNAL, rotation 0, type INTERNAL, state ON, \
             FLAG_DEFAULT_DISPLAY, FLAG_ROTATES_WITH_CONTENT}}\n    mCurrentOrientation=0\n\n\
             Logical Displays: size=1\n  Display 0:\n    mDisplayId=0\n    \
             mBaseDisplayInfo=DisplayInfo{{\"Built-in Screen\", displayId 0, real {w} x {h}, \
             largest app {w} x {h}, smallest app {w} x {h}, rotation 0, density {d} ({d}.0 x {d}.0) dpi, \
             state ON}}\n"
        )
    }

    /// `dumpsys input`: the touch screen's viewport and surface orientation.
    pub(super) fn dumpsys_input(&self) -> String {
        let (w, h) = self.size();
        format!(
            "INPUT MANAGER (dumpsys input)\n\nInput Manager State:\n  Interactive: true\n\n\
             Input Reader State (Nums of device: 1):\n  Device 1: virtio_input_multi_touch\n    \
             Sources: 0x00001002\n    KeyboardType: 1\n    Touch Input Mapper (mode - DIRECT):\n      \
             Viewport INTERNAL: displayId=0, uniqueId={UNIQUE_ID}, port=0, orientation=0, \
             logicalFrame=[0, 0, {w}, {h}], physicalFrame=[0, 0, {w}, {h}], deviceSize=[{w}, {h}], \
             isActive=[1]\n      SurfaceWidth: {w}px\n      SurfaceHeight: {h}px\n      \
             SurfaceOrientation: 0\n"
        )
    }
}

#[cfg(test)]
mod tests {
    use crate::emulator::sim::apps::Realism;
    use crate::emulator::sim::SimConfig;
    use crate::emulator::simdevice::phone::Phone;

    fn run(p: &mut Phone, line: &str) -> (String, i32) {
        let (o, st) = p.run(line);
        (String::from_utf8_lossy(&o).into_owned(), st)
    }

    /// The regular expressions adbutils 2.12 (`shell.py`: `rotation`, `_DISPLAY_RE`) and
    /// uiautomator2 apply, rewritten without a regex crate.
    #[test]
    fn display_and_input_dumps_give_size_density_and_rotation() {
        let cfg = SimConfig {
            width: 1080,
            height: 2400,
            realism: Realism::none(),
        };
        let mut p = Phone::new(cfg, 0);
        assert_eq!(
            run(&mut p, "wm size"),
            ("Physical size: 1080x2400\n".into(), 0)
        );
        assert_eq!(
            run(&mut p, "wm density"),
            ("Physical density: 420\n".into(), 0)
        );
        assert_eq!(run(&mut p, "wm size 10x10").1, 1);
        let (display, st) = run(&mut p, "dumpsys display");
        assert_eq!(st, 0);
        let first = display
            .lines()
            .find_map(|l| l.split_once("orientation=").map(|(_, r)| r))
            .expect("a line with orientation=");
        assert!(first.starts_with("0,"), "{first}");
        let viewport = display
            .lines()
            .find(|l| l.contains("DisplayViewport{"))
            .unwrap();
        let valid = viewport.find("valid=true, ").unwrap();
        let orientation = viewport.find("orientation=0, ").unwrap();
        let size = viewport
            .find("deviceWidth=1080, deviceHeight=2400")
            .unwrap();
        assert!(valid < orientation && orientation < size, "{viewport}");
        let (input, _) = run(&mut p, "dumpsys input");
        assert!(input.contains("\n      SurfaceOrientation: 0\n"), "{input}");
        assert!(input.contains("deviceSize=[1080, 2400]"), "{input}");
    }
}
