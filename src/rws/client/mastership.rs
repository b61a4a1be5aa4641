//! Mastership (rws.md §5) and RMMP (§2.6).

use super::*;

impl RwsClient {
    /// `GET /rw/mastership/{domain}`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn mastership(&self, domain: &str) -> Result<Mastership, RwsError> {
        let path = self.dialect.mastership(domain);
        let items = self.get_items(&path).await?;
        wire::mastership(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `POST …/mastership/{domain}` `request` (1.0 `?action=request`, 2.0
    /// `/request`; RWS 2.0's domain for RAPID data is `edit`). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 403 when another client or the
    /// FlexPendant holds it, or in manual mode without RMMP.
    pub async fn request_mastership(&self, domain: &str) -> Result<(), RwsError> {
        self.post(&self.dialect.mastership_action(domain, "request"), "").await
    }

    /// `POST …/mastership/{domain}` `release`. Never retried: a caller that
    /// must be sure reads [`RwsClient::mastership`] afterwards.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 400 when not held.
    pub async fn release_mastership(&self, domain: &str) -> Result<(), RwsError> {
        self.post(&self.dialect.mastership_action(domain, "release"), "").await
    }

    /// Run `f` while holding mastership of `domain`; mastership is released
    /// on every path, success or error, and a release failure is reported
    /// only when `f` succeeded.
    ///
    /// # Errors
    /// The request, `f`, or the release.
    pub async fn with_mastership<T, F, Fut>(&self, domain: &str, f: F) -> Result<T, RwsError>
    where
        F: FnOnce() -> Fut,
        Fut: std::future::Future<Output = Result<T, RwsError>>,
    {
        if let Err(e) = self.post(&self.dialect.mastership_action(domain, "request"), "").await {
            // A lost or unreadable answer may hide a granted request: release
            // it, so that mastership is never left held by a failed call.
            if matches!(e, RwsError::Transport { .. } | RwsError::Wire { .. }) {
                let _ = self.post(&self.dialect.mastership_action(domain, "release"), "").await;
            }
            return Err(e);
        }
        let result = f().await;
        let released = self.post(&self.dialect.mastership_action(domain, "release"), "").await;
        match (result, released) {
            (Ok(v), Ok(())) => Ok(v),
            (Ok(_), Err(e)) => Err(e),
            (Err(e), _) => Err(e),
        }
    }

    /// RMMP: `POST /users/rmmp` (`privilege=modify`), then `GET /users/rmmp/poll`
    /// until granted, denied or `attempts` polls (at least every 10 s, rws.md §2.6).
    /// Returns the final status (`GRANTED`, `DENIED`, `PENDING`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn request_rmmp(&self, attempts: usize, interval: Duration) -> Result<String, RwsError> {
        // RWS 2.0 replaces RMMP with the control station's write access.
        self.rws1_only("RMMP")?;
        self.post("/users/rmmp", "privilege=modify").await?;
        let mut status = String::from("PENDING");
        for _ in 0..attempts.max(1) {
            let items = self.get_items("/users/rmmp/poll").await?;
            let wire = |source| RwsError::Wire { path: "/users/rmmp/poll".into(), source };
            let item = items
                .iter()
                .find(|i| i.class == "user-rmmp-poll")
                .ok_or_else(|| wire(WireError::MissingItem { class: "user-rmmp-poll" }))?;
            status = item
                .field("status")
                .ok_or_else(|| wire(WireError::MissingField { class: item.class.clone(), field: "status" }))?
                .to_string();
            if status != "PENDING" {
                break;
            }
            tokio::time::sleep(interval).await;
        }
        Ok(status)
    }
}
