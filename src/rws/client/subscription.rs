//! WebSocket subscriptions (rws.md §9).

use super::*;

/// An open subscription group: its WebSocket, read with [`Subscription::next`].
pub struct Subscription {
    socket: tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
    location: String,
    group: String,
}

impl std::fmt::Debug for Subscription {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscription").field("location", &self.location).finish_non_exhaustive()
    }
}

impl Subscription {
    /// The next event message, or `None` once the controller closed the socket.
    /// Pings are answered by the socket layer; non-text frames are skipped.
    ///
    /// # Errors
    /// A broken socket or an unreadable event message.
    pub async fn next(&mut self) -> Result<Option<Vec<wire::SubscriptionEvent>>, RwsError> {
        use futures_util::StreamExt;
        loop {
            let Some(m) = self.socket.next().await else { return Ok(None) };
            let m = m.map_err(|e| RwsError::Transport {
                method: "WS",
                path: self.location.clone(),
                message: e.to_string(),
            })?;
            match m {
                tokio_tungstenite::tungstenite::Message::Text(t) => {
                    return wire::parse_events(t.as_str())
                        .map(Some)
                        .map_err(|source| RwsError::Wire { path: self.location.clone(), source });
                }
                tokio_tungstenite::tungstenite::Message::Close(_) => return Ok(None),
                _ => {}
            }
        }
    }
}

impl RwsClient {
    /// `POST /subscription` for these resources (e.g.
    /// `/rw/rapid/symbol/data/RAPID/T_ROB1/user/tcp;value`), then open the
    /// group's WebSocket (`Location`, subprotocol `robapi2_subscription`)
    /// with this session's cookies (rws.md §9). Priority 1 (medium) for all.
    ///
    /// # Errors
    /// Transport, authentication, controller refusal (e.g. 503 past two
    /// groups per client), or a refused WebSocket handshake.
    pub async fn subscribe(&self, resources: &[&str]) -> Result<Subscription, RwsError> {
        // Built in a block: the serializer is not Send and must not live
        // across the await below (a session runs on a multi-thread runtime).
        let form = {
            let mut form = form_urlencoded::Serializer::new(String::new());
            for (i, r) in resources.iter().enumerate() {
                let id = (i + 1).to_string();
                form.append_pair("resources", &id);
                form.append_pair(&id, r);
                form.append_pair(&format!("{id}-p"), "1");
            }
            form.finish()
        };
        let a = self.send("POST", "/subscription", Some(&form)).await?;
        if a.status >= 400 {
            // The 201 body only repeats the Location link; errors carry a status.
            self.check("/subscription", &a)?;
        }
        let Some(location) = a.location else {
            return Err(RwsError::Wire {
                path: "/subscription".into(),
                source: WireError::MissingItem { class: "Location" },
            });
        };
        let ws_error =
            |message: String| RwsError::Transport { method: "WS", path: location.clone(), message };
        let group = location.rsplit('/').next().unwrap_or("").to_string();
        let mut request =
            tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(location.as_str())
                .map_err(|e| ws_error(e.to_string()))?;
        request.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            reqwest::header::HeaderValue::from_static(self.dialect.subscription_protocol()),
        );
        if self.dialect == Dialect::Rws2 {
            if let Ok(v) = reqwest::header::HeaderValue::from_str(&self.basic()) {
                request.headers_mut().insert(reqwest::header::AUTHORIZATION, v);
            }
        }
        let base: reqwest::Url = reqwest::Url::parse(&self.base).map_err(|e| ws_error(e.to_string()))?;
        if let Some(c) = reqwest::cookie::CookieStore::cookies(&*self.jar, &base) {
            request.headers_mut().insert(reqwest::header::COOKIE, c);
        }
        let connector = tokio_tungstenite::Connector::Rustls(self.tls.clone());
        match tokio_tungstenite::connect_async_tls_with_config(request, None, false, Some(connector)).await {
            Ok((socket, _)) => Ok(Subscription { socket, location, group }),
            Err(e) => {
                // The group exists on the controller: free it, or it counts
                // against the per-client limit until logout.
                let path = format!("/subscription/{group}");
                if let Err(d) = self.send("DELETE", &path, None).await {
                    tracing::warn!(error = %d, "could not free subscription group {group}");
                }
                Err(ws_error(e.to_string()))
            }
        }
    }

    /// `DELETE /subscription/{group}`: ends a subscription on the controller
    /// (the WebSocket is closed first).
    ///
    /// # Errors
    /// Transport or controller refusal.
    pub async fn unsubscribe(&self, mut subscription: Subscription) -> Result<(), RwsError> {
        // The socket may already be gone; the DELETE is what frees the group.
        let _ = subscription.socket.close(None).await;
        let path = format!("/subscription/{}", subscription.group);
        let a = self.send("DELETE", &path, None).await?;
        self.check(&path, &a).map(|_| ())
    }
}
