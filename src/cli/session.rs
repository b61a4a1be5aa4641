//! Where session logs go (`docs/AUDIT.md`); what they record is the
//! library's (`toolcal::service::record`).

use clap::Args;
use std::path::PathBuf;

/// Where session logs go.
#[derive(Debug, Default, Clone, Args)]
pub(crate) struct AuditArgs {
    /// Directory of the session logs (default: $TOOLCAL_AUDIT_DIR, else ./sessions).
    #[arg(long = "audit-dir")]
    audit_dir: Option<PathBuf>,
    /// Sync every session step to disk (survives power loss), not only at the end.
    /// Sessions that write to a controller always do.
    #[arg(long)]
    audit_sync: bool,
    /// Do not write the HTML report beside the session log.
    #[arg(long)]
    no_html: bool,
}

impl AuditArgs {
    pub(crate) fn durability(&self) -> toolcal::audit::Durability {
        if self.audit_sync {
            toolcal::audit::Durability::Disk
        } else {
            toolcal::audit::Durability::Process
        }
    }

    pub(crate) fn dir(&self) -> PathBuf {
        self.audit_dir
            .clone()
            .or_else(|| std::env::var_os("TOOLCAL_AUDIT_DIR").map(PathBuf::from))
            .unwrap_or_else(|| PathBuf::from("sessions"))
    }

    pub(crate) fn options(&self, command: &str) -> toolcal::service::session::AuditOptions {
        toolcal::service::session::AuditOptions {
            dir: self.dir(),
            durability: self.durability(),
            command: command.into(),
            html: !self.no_html,
        }
    }
}
