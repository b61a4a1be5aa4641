//! Motion resources (rws.md §3): robtarget, jointtarget, mechanical units,
//! the controller's TCP calibration service.

use super::*;

impl RwsClient {
    /// `GET /rw/motionsystem/mechunits/{mechunit}/robtarget?tool=…&wobj=…&coordinate=…`
    ///
    /// # Errors
    /// Transport, authentication, controller refusal, unreadable answer.
    pub async fn robtarget(
        &self,
        mechunit: &str,
        tool: &str,
        wobj: &str,
        coordinate: Coordinate,
    ) -> Result<RobTarget, RwsError> {
        let path = wire::robtarget_path(mechunit, tool, wobj, coordinate);
        let items = self.get_items(&path).await?;
        RobTarget::from_items(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `GET /rw/motionsystem/mechunits/{mechunit}/jointtarget`
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn jointtarget(&self, mechunit: &str) -> Result<JointTarget, RwsError> {
        let path = wire::jointtarget_path(mechunit);
        let items = self.get_items(&path).await?;
        JointTarget::from_items(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `GET /rw/motionsystem/mechunits/{mechunit}?resource=static|dynamic`:
    /// `ms-mechunit` (static: `task-name`, `type`, `axes`…; dynamic:
    /// `tool-name`, `wobj-name`, `mode`, `coord-system`…).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn mechunit(&self, mechunit: &str, dynamic: bool) -> Result<Item, RwsError> {
        let resource = if dynamic { "dynamic" } else { "static" };
        let path = format!("/rw/motionsystem/mechunits/{}?resource={resource}", wire::encode(mechunit));
        self.item(&path, "ms-mechunit").await
    }

    /// The controller's TCP calibration (`POST /rw/rapid/tasks/{task}/motion/calib`,
    /// `method=TCP&type=POSE`): from 4 to 10 flange poses with the tip on a
    /// fixed point, the TCP and the max/min/mean error — a cross-check of
    /// toolcal's own solution.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn calib_tcp(
        &self,
        task: &str,
        flange_poses: &[crate::math::Iso3],
        tolerance_mm: f64,
    ) -> Result<Item, RwsError> {
        self.rws1_only("motion/calib")?;
        let mut form = format!("method=TCP&type=POSE&tolerance={tolerance_mm}");
        for (k, p) in flange_poses.iter().enumerate().take(10) {
            let q = crate::math::AbbQuaternion::from_unit_quat(&p.rotation).0;
            let t = p.translation.vector;
            let lit = format!("[{},{},{},{},{},{},{}]", t.x, t.y, t.z, q[0], q[1], q[2], q[3]);
            form.push_str(&format!("&point{}={}", k + 1, wire::encode(&lit)));
        }
        let path = format!("/rw/rapid/tasks/{}/motion/calib", wire::encode(task));
        let a = self.send("POST", &path, Some(&form)).await?;
        let items = self.check(&path, &a)?.unwrap_or_default();
        items
            .into_iter()
            .find(|i| i.class == "rap-calib-tcp")
            .ok_or(RwsError::Wire { path, source: WireError::MissingItem { class: "rap-calib-tcp" } })
    }
}
