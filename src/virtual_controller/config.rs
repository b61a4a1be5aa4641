//! `vc.toml`: the virtual controller's cell, RAPID and fault settings
//! (`docs/RWS.md`). Pure: the caller supplies the text and reads the module
//! files it names.

use super::controller::{Fault, FaultRule, Method, OpMode, RmmpPolicy};
use super::{Controller, ServerConfig, DEFAULT_MODULES};
use crate::math::PoseXyzEulerDeg;

#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct VcToml {
    system_name: Option<String>,
    opmode: Option<String>,
    motors_on: Option<bool>,
    rmmp_policy: Option<String>,
    flange_pose: Option<Vec<f64>>,
    joints_deg: Option<[f64; 6]>,
    base_frame: Option<Vec<f64>>,
    max_sessions: Option<usize>,
    /// Requests per kept-alive connection before the controller closes it.
    keep_alive_requests: Option<usize>,
    /// RW6: mastership is lost when the connection that requested it closes.
    mastership_follows_connection: Option<bool>,
    seed: Option<u64>,
    #[serde(default)]
    modules: Vec<String>,
    #[serde(default)]
    faults: Vec<FaultToml>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FaultToml {
    #[serde(default)]
    path: String,
    method: Option<String>,
    fault: String,
    value: Option<u64>,
    probability: Option<f64>,
    count: Option<u32>,
}

/// A `vc.toml` that cannot be used; the message names the key and value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

/// The module files a `vc.toml` names (`modules = [...]`), relative to the
/// file, so that the caller can read them before [`from_toml`].
///
/// # Errors
/// The text is not a valid `vc.toml`.
pub fn module_files(text: &str) -> Result<Vec<String>, ConfigError> {
    let c: VcToml = toml::from_str(text).map_err(|e| ConfigError(e.to_string()))?;
    Ok(c.modules)
}

/// Build the simulated controller and the server settings from a `vc.toml`
/// text; `modules` are the texts of the files [`module_files`] named, in
/// that order (loaded after [`DEFAULT_MODULES`]).
///
/// # Errors
/// Unknown keys, values out of range, an unreachable pose, a module that
/// does not parse — each named.
pub fn from_toml(text: &str, modules: &[String]) -> Result<(Controller, ServerConfig), ConfigError> {
    let c: VcToml = toml::from_str(text).map_err(|e| ConfigError(e.to_string()))?;
    let bad = ConfigError;
    let mut all: Vec<&str> = DEFAULT_MODULES.to_vec();
    all.extend(modules.iter().map(String::as_str));
    let mut vc = Controller::new(c.system_name.as_deref().unwrap_or("IRB4400-toolcal"), &all)
        .map_err(|e| bad(e.to_string()))?;
    match c.opmode.as_deref().map(str::to_ascii_uppercase).as_deref() {
        None | Some("AUTO") => vc.opmode = OpMode::Auto,
        Some("MANR") => vc.opmode = OpMode::Manr,
        Some(o) => return Err(bad(format!("opmode {o:?}: expected AUTO or MANR"))),
    }
    vc.motors_on = c.motors_on.unwrap_or(true);
    vc.rmmp_policy = match c.rmmp_policy.as_deref() {
        None | Some("grant") => RmmpPolicy::Grant,
        Some("deny") => RmmpPolicy::Deny,
        Some("pending") => RmmpPolicy::Pending,
        Some(o) => return Err(bad(format!("rmmp_policy {o:?}: expected grant, deny or pending"))),
    };
    let pose6 = |name: &str, p: &[f64]| {
        if p.len() != 6 || p.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!("{name} must be six numbers X,Y,Z,EZ,EY,EX (mm, degrees)")));
        }
        Ok(PoseXyzEulerDeg { xyz_mm: [p[0], p[1], p[2]], ezyx_deg: [p[3], p[4], p[5]] }.to_iso())
    };
    // joints_deg sets the arm; a flange_pose then moves tool0 there on the
    // joint branch nearest to those joints (so the two together choose the
    // configuration).
    if let Some(j) = c.joints_deg {
        vc.set_joints(j.map(f64::to_radians)).map_err(|e| bad(format!("joints_deg: {e}")))?;
    }
    if let Some(p) = &c.flange_pose {
        let target = pose6("flange_pose", p)?;
        vc.move_flange_to(&target).map_err(|e| bad(format!("flange_pose: {e}")))?;
    }
    if let Some(p) = &c.base_frame {
        vc.world_from_base = pose6("base_frame", p)?;
    }
    vc.seed_faults(c.seed.unwrap_or(0));
    for (k, f) in c.faults.iter().enumerate() {
        let v = f.value.unwrap_or(0);
        let fault = match f.fault.as_str() {
            "latency" => Fault::Latency(v),
            "status" => Fault::Status(
                u16::try_from(v)
                    .ok()
                    .filter(|s| (400..600).contains(s))
                    .ok_or_else(|| bad(format!("faults[{k}]: status {v} is not 400..599")))?,
            ),
            "malformed" => Fault::Malformed,
            "truncated" => Fault::Truncated,
            "drop_before" => Fault::DropBefore,
            "drop_after" => Fault::DropAfter,
            "restart" => Fault::Restart,
            "mastership_taken" => Fault::MastershipTaken,
            "slow_drip" => Fault::SlowDrip(v),
            "store_altered" => Fault::StoreAltered,
            o => return Err(bad(format!("faults[{k}]: unknown fault {o:?}"))),
        };
        let method = match f.method.as_deref().map(str::to_ascii_uppercase).as_deref() {
            None => None,
            Some("GET") => Some(Method::Get),
            Some("POST") => Some(Method::Post),
            Some("PUT") => Some(Method::Put),
            Some("DELETE") => Some(Method::Delete),
            Some(o) => return Err(bad(format!("faults[{k}]: method {o:?}"))),
        };
        let probability = f.probability.unwrap_or(1.0);
        if !(0.0..=1.0).contains(&probability) {
            return Err(bad(format!("faults[{k}]: probability {probability} is not in [0, 1]")));
        }
        vc.faults.push(FaultRule {
            path_contains: f.path.clone(),
            method,
            fault,
            probability,
            remaining: f.count,
        });
    }
    let d = ServerConfig::default();
    let config = ServerConfig {
        max_sessions: c.max_sessions.unwrap_or(d.max_sessions).max(1),
        keep_alive_requests: c.keep_alive_requests.unwrap_or(d.keep_alive_requests).max(1),
        mastership_follows_connection: c
            .mastership_follows_connection
            .unwrap_or(d.mastership_follows_connection),
        ..d
    };
    Ok((vc, config))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_and_modes_are_read_and_bad_values_named() {
        let (vc, cfg) = from_toml(
            "opmode = \"MANR\"\nrmmp_policy = \"deny\"\nmax_sessions = 3\nkeep_alive_requests = 7\n[[faults]]\npath = \"tRivetGun\"\nfault = \"store_altered\"\ncount = 1\n",
            &[],
        )
        .unwrap();
        assert_eq!((vc.opmode, vc.rmmp_policy, cfg.max_sessions), (OpMode::Manr, RmmpPolicy::Deny, 3));
        assert_eq!((cfg.keep_alive_requests, cfg.mastership_follows_connection), (7, true));
        assert_eq!(vc.faults[0].fault, Fault::StoreAltered);
        let e = from_toml("opmode = \"TEACH\"\n", &[]).unwrap_err();
        assert!(e.0.contains("TEACH"), "{e}");
        let e = from_toml("[[faults]]\nfault = \"gremlin\"\n", &[]).unwrap_err();
        assert!(e.0.contains("faults[0]") && e.0.contains("gremlin"), "{e}");
        assert!(from_toml("colour = 1\n", &[]).unwrap_err().0.contains("colour"));
        assert_eq!(module_files("modules = [\"a.mod\"]\n").unwrap(), vec!["a.mod".to_string()]);
    }
}
