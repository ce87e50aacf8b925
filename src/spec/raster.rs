//! The semantic BEV raster: channels, size, metres per pixel and the ego's pixel. Row 0 is the
//! far front, column 0 the far left; on the wire a raster is uint8 C×H×W, row-major.
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
pub struct RasterSpec {
    pub channels: Vec<String>,
    pub height: u32,
    pub width: u32,
    pub meters_per_pixel: f64,
    pub ego_row: u32,
    pub ego_col: u32,
    pub orientation: String,
    pub lane_centre_channel: String,
    /// The ego box the model was trained with (m), drawn in the `ego` channel when the server
    /// rasterizes observations and the request gives no `ego_size`. Absent: highway-env's ego
    /// (`Vehicle.LENGTH`, `Vehicle.WIDTH`), which every shipped model was trained on.
    #[serde(default = "default_ego_length_m")]
    pub ego_length_m: f64,
    #[serde(default = "default_ego_width_m")]
    pub ego_width_m: f64,
}

/// highway-env's `Vehicle.LENGTH` (m): the ego of the training data.
pub const DEFAULT_EGO_LENGTH_M: f64 = 5.0;
/// highway-env's `Vehicle.WIDTH` (m).
pub const DEFAULT_EGO_WIDTH_M: f64 = 2.0;

fn default_ego_length_m() -> f64 {
    DEFAULT_EGO_LENGTH_M
}

fn default_ego_width_m() -> f64 {
    DEFAULT_EGO_WIDTH_M
}

impl RasterSpec {
    pub fn num_channels(&self) -> usize {
        self.channels.len()
    }

    /// Pixels of one channel plane.
    pub fn plane(&self) -> usize {
        self.height as usize * self.width as usize
    }

    /// Bytes of one uint8 C×H×W raster.
    pub fn bytes(&self) -> usize {
        self.channels.len() * self.plane()
    }

    /// Index of the named channel, if the raster has it.
    pub fn channel(&self, name: &str) -> Option<usize> {
        self.channels.iter().position(|c| c == name)
    }

    /// Index of the lane-centre channel (post-tuning's likelihood map); a checked manifest
    /// always has it.
    pub fn lane_channel_index(&self) -> usize {
        self.channel(&self.lane_centre_channel).unwrap_or(0)
    }

    /// Err naming what is wrong: empty sizes, the ego pixel outside the raster, a scale that is
    /// not a positive number, or a lane-centre channel that is not one of the channels.
    pub fn check(&self) -> Result<(), String> {
        if self.channels.is_empty() || self.height == 0 || self.width == 0 {
            return Err("raster: channels, height and width must be non-empty".into());
        }
        if self.ego_row >= self.height || self.ego_col >= self.width {
            return Err(format!(
                "raster: ego pixel ({}, {}) outside {}x{}",
                self.ego_row, self.ego_col, self.height, self.width
            ));
        }
        if !(self.meters_per_pixel.is_finite() && self.meters_per_pixel > 0.0) {
            return Err("raster.meters_per_pixel: expected a positive number".into());
        }
        for (name, v) in [("ego_length_m", self.ego_length_m), ("ego_width_m", self.ego_width_m)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("raster.{name}: expected a positive number, got {v}"));
            }
        }
        if self.channel(&self.lane_centre_channel).is_none() {
            return Err(format!(
                "raster.lane_centre_channel: {:?} is not one of the channels",
                self.lane_centre_channel
            ));
        }
        Ok(())
    }
}

/// The shipped models' raster (64 × 32 at 2 m/px, the ego at row 56, column 16), for tests.
#[cfg(test)]
pub(crate) fn models_raster() -> RasterSpec {
    serde_json::from_value(serde_json::json!({
        "channels": ["drivable", "lane_centerline", "lane_divider", "vehicles", "ego"],
        "height": 64, "width": 32, "meters_per_pixel": 2.0, "ego_row": 56, "ego_col": 16,
        "orientation": "row0_front_col0_left", "lane_centre_channel": "lane_centerline"
    }))
    .unwrap_or_else(|e| panic!("the models' raster spec: {e}"))
}
