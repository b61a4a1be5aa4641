//! The file service (rws.md §6.1).

use super::*;

/// `/fileservice/…` for a controller path such as `$HOME/toolcal/x.mod`:
/// environment variables kept, other segments percent-encoded.
pub(super) fn fileservice_path(controller_path: &str) -> String {
    format!(
        "/fileservice/{}",
        controller_path
            .split('/')
            .map(|p| if p.starts_with('$') { p.to_string() } else { wire::encode(p) })
            .collect::<Vec<_>>()
            .join("/")
    )
}

/// One entry of a controller directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DirEntry {
    /// Name as the controller shows it.
    pub name: String,
    /// A directory (`fs-dir`) rather than a file (`fs-file`).
    pub is_dir: bool,
    /// File size in bytes, when given.
    pub size: Option<u64>,
}

impl RwsClient {
    /// `PUT /fileservice/{path}` (e.g. `$HOME/TcToolData.mod`). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn upload(&self, controller_path: &str, text: &str) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path);
        let a = self.send("PUT", &path, Some(text)).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `GET /fileservice/{path}`: a file's bytes, exactly as stored.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 404 for a missing file.
    pub async fn download(&self, controller_path: &str) -> Result<Vec<u8>, RwsError> {
        let path = fileservice_path(controller_path);
        self.read(|| async {
            let a = self.send("GET", &path, None).await?;
            if a.status >= 400 {
                self.check(&path, &a)?;
            }
            Ok(a.bytes)
        })
        .await
    }

    /// `PUT /fileservice/{path}` with raw bytes (a backup, a binary
    /// configuration file). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn upload_bytes(&self, controller_path: &str, bytes: &[u8]) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path);
        let a = self.send_bytes("PUT", &path, Some(bytes)).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `DELETE /fileservice/{path}`: a file, or a directory with its contents.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn delete_file(&self, controller_path: &str) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path.trim_end_matches('/'));
        let a = self.send("DELETE", &path, None).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `GET /fileservice/{dir}`: the directory's entries (rws.md §7).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 404 `SYS_CTRL_E_DIR_NOT_EXIST` for a missing directory.
    pub async fn list_dir(&self, controller_dir: &str) -> Result<Vec<DirEntry>, RwsError> {
        let path = fileservice_path(controller_dir.trim_end_matches('/'));
        let items = self
            .read(|| async {
                let a = self.send("GET", &path, None).await?;
                Ok(self.check(&path, &a)?.unwrap_or_default())
            })
            .await?;
        Ok(items
            .into_iter()
            .filter(|i| i.class == "fs-dir" || i.class == "fs-file")
            .map(|i| DirEntry {
                is_dir: i.class == "fs-dir",
                size: i.field("fs-size").and_then(|v| v.parse().ok()),
                name: i.title.unwrap_or_default(),
            })
            .collect())
    }

    /// `POST /fileservice/{parent}` with `fs-action=create&fs-newname={name}`;
    /// `name` may be `a/b` (both are created).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn create_dir(&self, controller_parent: &str, name: &str) -> Result<(), RwsError> {
        let path = fileservice_path(controller_parent.trim_end_matches('/'));
        let form = format!("fs-action=create&fs-newname={}", wire::encode(name));
        let a = self.send("POST", &path, Some(&form)).await?;
        self.check(&path, &a).map(|_| ())
    }

    /// `POST /fileservice/{path}` with `fs-action=rename`: a file or a
    /// directory gets `new_name` in the same directory, or moves when
    /// `new_name` is an absolute `/fileservice/...` path.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 409 when the target exists.
    pub async fn rename(&self, controller_path: &str, new_name: &str) -> Result<(), RwsError> {
        self.file_op(controller_path, "rename", new_name, false).await
    }

    /// `POST /fileservice/{path}` with `fs-action=copy`; `overwrite` replaces
    /// an existing file (`fs-overwrite=true`).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; 409 when the target exists and `overwrite` is false.
    pub async fn copy(&self, controller_path: &str, new_name: &str, overwrite: bool) -> Result<(), RwsError> {
        self.file_op(controller_path, "copy", new_name, overwrite).await
    }

    pub(super) async fn file_op(
        &self,
        controller_path: &str,
        action: &str,
        new_name: &str,
        overwrite: bool,
    ) -> Result<(), RwsError> {
        let path = fileservice_path(controller_path.trim_end_matches('/'));
        let mut form = format!("fs-action={action}&fs-newname={}", wire::encode(new_name));
        if overwrite {
            form.push_str("&fs-overwrite=true");
        }
        let a = self.send("POST", &path, Some(&form)).await?;
        self.check(&path, &a).map(|_| ())
    }
}
