//! Panel, RAPID execution, speed ratio and the I/O signals (rws.md §7): the
//! key switch, motors, start/stop/resetpp, the tool changer's signals.

use super::*;

impl Controller {
    /// Turn the key switch: a new operating mode stops RAPID and switches
    /// the motors off, as on an IRC5; subscribers are told of each change.
    pub fn set_opmode(&mut self, mode: OpMode) {
        if self.opmode == mode {
            return;
        }
        self.opmode = mode;
        self.events.push(Change::OpMode { mode: mode.as_str().into() });
        if self.running {
            self.running = false;
            self.events.push(Change::Execution { state: "stopped".into() });
        }
        if self.motors_on {
            self.motors_on = false;
            self.events.push(Change::CtrlState { state: "motoroff".into() });
        }
    }

    /// Set an input signal as the process would (the tool changer's
    /// sensors); subscribers are told.
    ///
    /// # Errors
    /// No such signal, or a value out of its range.
    pub fn set_input(&mut self, path: &str, value: u64) -> Result<(), VcError> {
        let i = self
            .signals
            .iter()
            .position(|s| s.path().eq_ignore_ascii_case(path))
            .ok_or_else(|| VcError::NoSignal(path.to_string()))?;
        if value > self.signals[i].kind.max() {
            return Err(self.signals[i].out_of_range(&value.to_string()));
        }
        self.write_signal(i, value);
        Ok(())
    }

    /// The signal at `network/device/name`, or by bare name when `bare` is
    /// allowed (RW 6 accepts a bare name on GET, not on set; rws.md §7.4).
    pub(super) fn find_signal(&self, parts: &[&str], bare: bool) -> Option<usize> {
        let eq = |a: &str, b: &str| a.eq_ignore_ascii_case(b);
        self.signals.iter().position(|s| match parts {
            [n, d, name] => eq(n, &s.network) && eq(d, &s.device) && eq(name, &s.name),
            [name] if bare => eq(name, &s.name),
            _ => false,
        })
    }

    pub(super) fn no_signal(&self, req: &Request, parts: &[&str]) -> Response {
        self.error(req, 400, -1073445865, &format!("rws_iosystem.cpp[40] no signal {}", parts.join("/")))
    }

    /// `GET /rw/iosystem/signals/{network}/{device}/{signal}` → `ios-signal`.
    pub(super) fn signal(&self, req: &Request, parts: &[&str]) -> Response {
        let Some(i) = self.find_signal(parts, true) else { return self.no_signal(req, parts) };
        let s = &self.signals[i];
        let fields = vec![
            ("name", s.name.clone()),
            ("type", s.kind.as_str().into()),
            ("category", String::new()),
            ("lvalue", s.value.to_string()),
            ("lstate", "not simulated".into()),
            ("unitnm", s.device.clone()),
            ("phstate", "valid".into()),
            ("pvalue", s.value.to_string()),
        ];
        self.state(req, "iosystem", &[("ios-signal", &s.path(), fields)])
    }

    /// `POST …/{network}/{device}/{signal}?action=set`, `lvalue=N`: outputs
    /// only, in range; subscribers are told.
    pub(super) fn set_signal(&mut self, req: &Request, parts: &[&str]) -> Response {
        let Some(i) = self.find_signal(parts, false) else { return self.no_signal(req, parts) };
        if !self.signals[i].kind.is_output() {
            let msg = format!("rws_iosystem.cpp[52] {} is an input", self.signals[i].name);
            return self.error(req, 400, code::REJECT, &msg);
        }
        let value = match self.signals[i].parse_value(req.form("lvalue").unwrap_or("")) {
            Ok(v) => v,
            Err(e) => return self.error(req, 400, code::INVALIDARG, &format!("rws_iosystem.cpp[55] {e}")),
        };
        self.write_signal(i, value);
        self.no_content(req)
    }

    /// `POST /rw/panel/ctrlstate?action=setctrlstate`, `ctrl-state=motoron|motoroff`
    /// (rws.md §7.1). Remote motors-on needs AUTO (in manual the enabling
    /// device is the operator's); motors off stops RAPID.
    pub(super) fn set_ctrl_state(&mut self, req: &Request) -> Response {
        let on = match req.form("ctrl-state") {
            Some("motoron") => true,
            Some("motoroff") => false,
            other => {
                let msg = format!(
                    "rws_panel.cpp[40] ctrl-state {:?} is not motoron or motoroff",
                    other.unwrap_or("")
                );
                return self.error(req, 400, code::INVALIDARG, &msg);
            }
        };
        if on && self.opmode != OpMode::Auto {
            return self.error(req, 400, code::REJECT, "rws_panel.cpp[44] motors on needs AUTO");
        }
        if self.motors_on != on {
            self.motors_on = on;
            let state = if on { "motoron" } else { "motoroff" };
            self.events.push(Change::CtrlState { state: state.into() });
            self.log_event(req, 1, 10011, "Motors state", state);
        }
        if !on && self.running {
            self.running = false;
            self.events.push(Change::Execution { state: "stopped".into() });
        }
        self.no_content(req)
    }

    /// `POST /rw/rapid/execution?action=start|stop|resetpp` (rws.md §7.2):
    /// start needs every documented field, AUTO, motors on, RAPID stopped and
    /// the RAPID mastership free or ours; a wrong state is
    /// `SYS_CTRL_E_EXEC_STATE`.
    pub(super) fn execution_action(&mut self, req: &Request, action: &str) -> Response {
        const EXEC_STATE: i64 = -1073442809;
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        match action {
            "start" => {
                let fields = ["regain", "execmode", "cycle", "condition", "stopatbp", "alltaskbytsp"];
                if let Some(missing) = fields.iter().find(|f| req.form(f).is_none()) {
                    return self.error(
                        req,
                        400,
                        code::INVALIDARG,
                        &format!("rws_execution.cpp[60] no {missing}"),
                    );
                }
                if self.opmode != OpMode::Auto || !self.motors_on || self.running {
                    let why = if self.running { "already running" } else { "needs AUTO and motors on" };
                    return self.error(req, 400, EXEC_STATE, &format!("rws_execution.cpp[70] start: {why}"));
                }
                self.running = true;
                self.events.push(Change::Execution { state: "running".into() });
                self.log_event(req, 1, 10052, "Program started", "T_ROB1");
            }
            "stop" => {
                if self.running {
                    self.running = false;
                    self.events.push(Change::Execution { state: "stopped".into() });
                    self.log_event(req, 1, 10053, "Program stopped", "T_ROB1");
                }
            }
            _ => {
                if self.running {
                    return self.error(req, 400, EXEC_STATE, "rws_execution.cpp[80] resetpp while running");
                }
            }
        }
        self.no_content(req)
    }

    /// Set signal `i`; subscribers hear of a change, not of a rewrite.
    pub(super) fn write_signal(&mut self, i: usize, value: u64) {
        let sig = &mut self.signals[i];
        if sig.value != value {
            sig.value = value;
            self.events.push(Change::Signal { path: sig.path(), value });
        }
    }

    /// `POST /rw/panel/speedratio?action=setspeedratio`, `speed-ratio=0..100`.
    pub(super) fn set_speed_ratio(&mut self, req: &Request) -> Response {
        match req.form("speed-ratio").and_then(|v| v.parse::<u8>().ok()).filter(|v| *v <= 100) {
            Some(v) => {
                self.speed_ratio = v;
                self.no_content(req)
            }
            None => self.error(
                req,
                400,
                code::INVALIDARG,
                &format!(
                    "rws_panel.cpp[70] speed-ratio {:?} is not 0..100",
                    req.form("speed-ratio").unwrap_or("")
                ),
            ),
        }
    }
}
