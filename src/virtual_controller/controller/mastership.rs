//! Mastership (rws.md §5) and RMMP, manual mode's write privilege (§2.6).

use super::*;

impl Controller {
    /// A session ended (logout or expiry): it loses mastership and RMMP.
    pub fn end_session(&mut self, session: SessionId) {
        self.mastership.retain(|_, h| *h != Holder::Session(session));
        self.rmmp.retain(|s| *s != session);
    }

    /// The session's connections all closed (a killed client): RW6 frees
    /// mastership with its connection (rws.md §5.2); the session lives on.
    pub fn release_mastership_of(&mut self, session: SessionId) {
        self.mastership.retain(|_, h| *h != Holder::Session(session));
    }

    pub(super) fn domain_ok(domain: &str) -> bool {
        matches!(domain, "rapid" | "motion" | "cfg")
    }

    pub(super) fn mastership_state(&self, req: &Request, domain: &str) -> Response {
        if !Self::domain_ok(domain) {
            return self.error(req, 404, code::FAIL, &format!("rws_mastership.cpp[40] no domain {domain}"));
        }
        let (m, me) = match self.mastership.get(domain) {
            None => ("nomaster", false),
            Some(Holder::Pendant) => ("local", false),
            Some(Holder::Session(s)) => ("remote", *s == req.session),
        };
        self.state(
            req,
            "mastership",
            &[(
                "msh-resource",
                domain,
                vec![
                    ("uid", "1".into()),
                    ("location", String::new()),
                    ("alias", String::new()),
                    ("application", "RobAPI2-Client".into()),
                    ("mastership", m.into()),
                    ("mastershipheldbyme", if me { "TRUE" } else { "FALSE" }.into()),
                ],
            )],
        )
    }

    pub(super) fn mastership_action(&mut self, req: &Request, domain: &str, action: &str) -> Response {
        if !Self::domain_ok(domain) {
            return self.error(req, 404, code::FAIL, &format!("rws_mastership.cpp[40] no domain {domain}"));
        }
        let me = Holder::Session(req.session);
        match (action, self.mastership.get(domain).copied()) {
            ("request", Some(h)) if h != me => self.error(
                req,
                403,
                code::RESOURCE_HELD,
                "rws_mastership.cpp[77] mastership held by another client",
            ),
            ("request", _) if self.opmode == OpMode::Manr && !self.rmmp.contains(&req.session) => {
                self.error(req, 403, code::REJECT, "rws_mastership.cpp[81] manual mode: request RMMP first")
            }
            ("request", _) => {
                self.mastership.insert(domain.into(), me);
                self.no_content(req)
            }
            ("release", Some(h)) if h == me => {
                self.mastership.remove(domain);
                self.no_content(req)
            }
            _ => self.error(req, 400, code::RESOURCE_NOT_HELD, "rws_mastership.cpp[95] mastership not held"),
        }
    }

    pub(super) fn rmmp_request(&mut self, req: &Request) -> Response {
        let status = match self.rmmp_policy {
            RmmpPolicy::Grant => {
                if !self.rmmp.contains(&req.session) {
                    self.rmmp.push(req.session);
                }
                "GRANTED"
            }
            RmmpPolicy::Deny => "DENIED",
            RmmpPolicy::Pending => "PENDING",
        };
        self.rmmp_requests.insert(req.session, status);
        Response { status: 202, content_type: self.ctype(req), body: String::new() }
    }

    pub(super) fn rmmp_poll(&self, req: &Request) -> Response {
        match self.rmmp_requests.get(&req.session) {
            Some(status) => self.state(
                req,
                "users",
                &[("user-rmmp-poll", "poll", vec![("code", "0".into()), ("status", status.to_string())])],
            ),
            None => self.state(
                req,
                "users",
                &[(
                    "user-rmmp-poll",
                    "poll",
                    vec![("code", "-1073445870".into()), ("status", "NO SUCH REQUEST".into())],
                )],
            ),
        }
    }
}
