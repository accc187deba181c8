//! Solar geometry and irradiance on vertical walls.
//!
//! Solar position after Duffie & Beckman, *Solar Engineering of Thermal Processes*
//! (4th ed., §1.6–1.8): declination by Cooper's equation, the equation of time by Spencer
//! (1971). Beam normal irradiance from the weather file's global and diffuse horizontal
//! values; the wall receives beam on its incidence angle, half the isotropic sky diffuse
//! and half the ground-reflected global (isotropic-sky model, D&B §2.15, for a vertical
//! surface: (1 + cos 90°)/2 = (1 − cos 90°)/2 = 1/2).

use hvacrl_config::SiteConfig;

/// Sun below this elevation (sin) contributes no beam: avoids dividing by ~0 at dawn.
const MIN_SIN_ELEVATION: f64 = 0.05;

/// Where the building stands.
#[derive(Clone, Copy, Debug)]
pub struct Site {
    latitude_rad: f64,
    /// Minutes to add to local clock time to get solar time, before the equation of time.
    longitude_correction_min: f64,
    ground_reflectance: f64,
}

/// Sun position at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SunPosition {
    /// sin of the elevation angle (= cos of the zenith angle).
    pub sin_elevation: f64,
    /// Solar azimuth, radians clockwise from north.
    pub azimuth_rad: f64,
}

impl Site {
    /// From the config's site section.
    pub fn new(cfg: &SiteConfig) -> Site {
        Site {
            latitude_rad: cfg.latitude_deg.to_radians(),
            longitude_correction_min: 4.0 * (cfg.longitude_deg - cfg.timezone_meridian_deg),
            ground_reflectance: cfg.ground_reflectance,
        }
    }

    /// Sun position on day of year `doy` (1-based) at local clock minute `minute`.
    pub fn sun(&self, doy: u32, minute: f64) -> SunPosition {
        let n = doy as f64;
        let b = (n - 1.0) * std::f64::consts::TAU / 365.0;
        // Spencer's equation of time, minutes.
        let eot = 229.2
            * (0.000075 + 0.001868 * b.cos()
                - 0.032077 * b.sin()
                - 0.014615 * (2.0 * b).cos()
                - 0.04089 * (2.0 * b).sin());
        // Cooper's declination.
        let decl = (23.45f64).to_radians() * ((284.0 + n) * std::f64::consts::TAU / 365.0).sin();
        let solar_min = minute + self.longitude_correction_min + eot;
        let hour_angle = ((solar_min / 60.0) - 12.0) * 15f64.to_radians();
        let (sl, cl) = self.latitude_rad.sin_cos();
        let (sd, cd) = decl.sin_cos();
        let sin_el = sl * sd + cl * cd * hour_angle.cos();
        let cos_el = (1.0 - sin_el * sin_el).max(0.0).sqrt();
        // Azimuth from north, clockwise; east in the morning (negative hour angle).
        let azimuth = if cos_el < 1e-9 {
            std::f64::consts::PI
        } else {
            let cos_az = ((sd - sin_el * sl) / (cos_el * cl)).clamp(-1.0, 1.0);
            let a = cos_az.acos();
            if hour_angle > 0.0 {
                std::f64::consts::TAU - a
            } else {
                a
            }
        };
        SunPosition {
            sin_elevation: sin_el,
            azimuth_rad: azimuth,
        }
    }

    /// Total irradiance on a vertical wall of azimuth `wall_azimuth_deg` (clockwise from
    /// north), W/m², from global and diffuse horizontal irradiance.
    pub fn vertical_irradiance(
        &self,
        sun: SunPosition,
        global_horizontal: f64,
        diffuse_horizontal: f64,
        wall_azimuth_deg: f64,
    ) -> f64 {
        let ghi = global_horizontal.max(0.0);
        // Diffuse is part of global: a record with diffuse > global is capped at global.
        let dhi = diffuse_horizontal.clamp(0.0, ghi);
        let beam_h = (ghi - dhi).max(0.0);
        let beam = if sun.sin_elevation > MIN_SIN_ELEVATION {
            let dni = beam_h / sun.sin_elevation;
            let cos_el = (1.0 - sun.sin_elevation.powi(2)).sqrt();
            let cos_inc = cos_el * (sun.azimuth_rad - wall_azimuth_deg.to_radians()).cos();
            dni * cos_inc.max(0.0)
        } else {
            0.0
        };
        beam + 0.5 * dhi + 0.5 * self.ground_reflectance * ghi
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn beijing() -> Site {
        Site::new(&hvacrl_config::Config::defaults().site)
    }

    #[test]
    fn noon_sun_is_south_and_high_in_august() {
        let site = beijing();
        // Around 12:15 local clock time solar noon at 116.4° E, UTC+8.
        let sun = site.sun(220, 12.0 * 60.0 + 15.0);
        let elevation = sun.sin_elevation.asin().to_degrees();
        // 90 - 39.9 + declination (~ +15.6° on Aug 8) ≈ 65.7°.
        assert!((elevation - 65.7).abs() < 1.5, "elevation {elevation}");
        assert!((sun.azimuth_rad.to_degrees() - 180.0).abs() < 10.0);
        // Morning sun in the east, afternoon in the west.
        assert!(site.sun(220, 8.0 * 60.0).azimuth_rad.to_degrees() < 120.0);
        assert!(site.sun(220, 16.0 * 60.0).azimuth_rad.to_degrees() > 240.0);
    }

    #[test]
    fn south_wall_gets_more_than_north_at_noon() {
        let site = beijing();
        let sun = site.sun(220, 12.0 * 60.0 + 15.0);
        let south = site.vertical_irradiance(sun, 850.0, 90.0, 180.0);
        let north = site.vertical_irradiance(sun, 850.0, 90.0, 0.0);
        assert!(south > north + 100.0, "south {south} north {north}");
        // North wall sees only diffuse + ground reflection at noon.
        assert!((north - (45.0 + 85.0)).abs() < 1e-6, "north {north}");
        // Night: nothing.
        let night = site.sun(220, 0.0);
        assert_eq!(site.vertical_irradiance(night, 0.0, 0.0, 180.0), 0.0);
    }
}
