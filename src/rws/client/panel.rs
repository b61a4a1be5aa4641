//! Controller, panel, execution, I/O and event log (rws.md §7-8).

use super::*;

impl RwsClient {
    /// `GET /rw/system`: the controller's identity fields.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn system(&self) -> Result<Item, RwsError> {
        let items = self.get_items("/rw/system").await?;
        items.into_iter().find(|i| i.class == "sys-system-li").ok_or(RwsError::Wire {
            path: "/rw/system".into(),
            source: WireError::MissingItem { class: "sys-system-li" },
        })
    }

    /// `GET /ctrl`: the controller's identity (`ctrl-identity-info-li`:
    /// `ctrl-name`, `ctrl-type`, `ctrl-id`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn controller_identity(&self) -> Result<Item, RwsError> {
        self.item("/ctrl", "ctrl-identity-info-li").await
    }

    /// `GET /rw/rapid/tasks`: one `rap-task-li` per task (`name`, `type`,
    /// `taskstate`, `excstate`, `active`, `motiontask`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn tasks(&self) -> Result<Vec<Item>, RwsError> {
        let items = self.get_items("/rw/rapid/tasks").await?;
        Ok(items.into_iter().filter(|i| i.class == "rap-task-li").collect())
    }

    /// `GET /rw/iosystem/signals/{network}/{device}/{name}`: the logical
    /// value (`lvalue`) of `signal` = `network/device/name`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; an unknown signal is a controller error.
    pub async fn signal(&self, signal: &str) -> Result<String, RwsError> {
        let path = wire::signal_path(signal);
        let item = self.item(&path, "ios-signal").await?;
        item.field("lvalue").map(String::from).ok_or(RwsError::Wire {
            path,
            source: WireError::MissingField { class: item.class.clone(), field: "lvalue" },
        })
    }

    /// Set an output signal (`lvalue=N`). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; inputs and out-of-range values are refused.
    pub async fn set_signal(&self, signal: &str, value: u64) -> Result<(), RwsError> {
        self.post(&self.dialect.set_signal(signal), &format!("lvalue={value}")).await
    }

    /// Start RAPID (`regain=continue&execmode=continue&cycle=…&condition=none&stopatbp=disabled&alltaskbytsp=false`);
    /// `once` runs the program one cycle, else `forever`. Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; a wrong state (motors off, manual mode,
    /// already running) is `SYS_CTRL_E_EXEC_STATE`.
    pub async fn start_rapid(&self, once: bool) -> Result<(), RwsError> {
        let cycle = if once { "once" } else { "forever" };
        let form = format!(
            "regain=continue&execmode=continue&cycle={cycle}&condition=none&stopatbp=disabled&alltaskbytsp=false"
        );
        self.post(&self.dialect.execution_action("start"), &form).await
    }

    /// Stop RAPID (`stopmode=stop&usetsp=normal`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn stop_rapid(&self) -> Result<(), RwsError> {
        self.post(&self.dialect.execution_action("stop"), "stopmode=stop&usetsp=normal").await
    }

    /// Move the program pointer to main (RAPID stopped).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn reset_pp(&self) -> Result<(), RwsError> {
        self.post(&self.dialect.execution_action("resetpp"), "").await
    }

    /// Motors on or off (`ctrl-state=motoron|motoroff`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; motors on outside AUTO is refused.
    pub async fn set_motors(&self, on: bool) -> Result<(), RwsError> {
        let state = if on { "motoron" } else { "motoroff" };
        self.post(self.dialect.set_ctrlstate(), &format!("ctrl-state={state}")).await
    }

    /// `GET /rw/panel/speedratio`: the speed override, percent.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; a value that is not 0..=100.
    pub async fn speedratio(&self) -> Result<u8, RwsError> {
        let path = "/rw/panel/speedratio";
        let item = self.item(path, "pnl-speedratio").await?;
        let raw = item.field("speedratio").unwrap_or("");
        raw.trim().parse::<u8>().ok().filter(|v| *v <= 100).ok_or_else(|| RwsError::Wire {
            path: path.into(),
            source: WireError::BadNumber {
                class: item.class.clone(),
                field: "speedratio",
                value: raw.into(),
            },
        })
    }

    /// Set the speed override (0..=100 %). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; the controller refuses a value above 100.
    pub async fn set_speedratio(&self, percent: u8) -> Result<(), RwsError> {
        self.post(self.dialect.set_speedratio(), &format!("speed-ratio={percent}")).await
    }

    pub(super) async fn item(&self, path: &str, class: &'static str) -> Result<Item, RwsError> {
        let items = self.get_items(path).await?;
        items
            .into_iter()
            .find(|i| i.class == class)
            .ok_or(RwsError::Wire { path: path.into(), source: WireError::MissingItem { class } })
    }

    /// `GET /rw/panel/opmode` → `AUTO`, `MANR`, …
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn opmode(&self) -> Result<String, RwsError> {
        let items = self.get_items("/rw/panel/opmode").await?;
        wire::op_mode(&items).map_err(|source| RwsError::Wire { path: "/rw/panel/opmode".into(), source })
    }

    /// `GET /rw/panel/ctrlstate` → `motoron`, …
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn ctrlstate(&self) -> Result<String, RwsError> {
        let path = self.dialect.ctrlstate();
        let items = self.get_items(path).await?;
        wire::ctrl_state(&items).map_err(|source| RwsError::Wire { path: path.into(), source })
    }

    /// `GET /rw/rapid/execution` → `running` or `stopped`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn execution(&self) -> Result<String, RwsError> {
        let items = self.get_items("/rw/rapid/execution").await?;
        wire::exec_state(&items)
            .map_err(|source| RwsError::Wire { path: "/rw/rapid/execution".into(), source })
    }

    /// `GET /rw/elog/{domain}?lang=en&limit=N`: the newest event-log messages.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn elog(&self, domain: u32, limit: usize) -> Result<Vec<Item>, RwsError> {
        let items = self.get_items(&format!("/rw/elog/{domain}?lang=en&limit={limit}")).await?;
        Ok(items.into_iter().filter(|i| i.class == "elog-message-li").collect())
    }
}
