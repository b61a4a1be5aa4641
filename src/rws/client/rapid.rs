//! RAPID data and modules (rws.md §4, §6): values, writes, properties,
//! set-syncpers, module save, loadmod/unloadmod.

use super::*;

impl RwsClient {
    /// `GET /rw/rapid/symbol/data/RAPID/{task}[/{module}]/{symbol}`: the value as a RAPID literal.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`]; an unknown symbol is a controller error.
    pub async fn symbol_value(
        &self,
        task: &str,
        module: Option<&str>,
        symbol: &str,
    ) -> Result<String, RwsError> {
        let path = self.dialect.symbol_data(task, module, symbol);
        let items = self.get_items(&path).await?;
        wire::symbol_value(&items).map_err(|source| RwsError::Wire { path, source })
    }

    /// `POST …/{symbol}?action=set`, `value=<literal>`. Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn set_symbol(
        &self,
        task: &str,
        module: Option<&str>,
        symbol: &str,
        literal: &str,
    ) -> Result<(), RwsError> {
        let path = self.dialect.symbol_set(task, module, symbol);
        self.post(&path, &wire::set_value_form(literal)).await
    }

    /// `POST /rw/rapid/modules/{module}?action=set-syncpers&task={task}`:
    /// copy the current PERS values into the module text, so a written tool
    /// survives a program reset or reload (rws.md §4.6).
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn set_syncpers(&self, task: &str, module: &str) -> Result<(), RwsError> {
        self.rws1_only("set-syncpers")?;
        self.post(
            &format!(
                "/rw/rapid/modules/{}?action=set-syncpers&task={}",
                wire::encode(module),
                wire::encode(task)
            ),
            "",
        )
        .await
    }

    /// Save `module` with its current PERS values as `dir/name` on the
    /// controller's file service (`dir` e.g. [`Dialect::home`]). On RWS 2.0,
    /// which documents no `set-syncpers`, this is how a written value is
    /// made to survive a reload (rws.md §18). Never retried.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn save_module(&self, task: &str, module: &str, dir: &str, name: &str) -> Result<(), RwsError> {
        let form = format!("name={}&path={}", wire::encode(name), wire::encode(dir));
        self.post(&self.dialect.module_save(task, module), &form).await
    }

    /// `GET /rw/rapid/modules/{module}?task={task}&resource=module-text`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn module_text(&self, task: &str, module: &str) -> Result<String, RwsError> {
        let path = self.dialect.module_text(task, module);
        let items = self.get_items(&path).await?;
        items
            .iter()
            .find(|i| i.class == "rap-module-text")
            .and_then(|i| i.field("module-text").map(String::from))
            .ok_or(RwsError::Wire { path, source: WireError::MissingItem { class: "rap-module-text" } })
    }

    /// `GET /rw/rapid/modules?task={task}`: `(name, type)` of each module.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn modules(&self, task: &str) -> Result<Vec<(String, String)>, RwsError> {
        let items = self.get_items(&self.dialect.modules(task)).await?;
        Ok(items
            .iter()
            .filter(|i| i.class == "rap-module-info-li")
            .map(|i| (i.field("name").unwrap_or("").to_string(), i.field("type").unwrap_or("").to_string()))
            .collect())
    }

    /// `GET /rw/rapid/symbol/properties/RAPID/{task}[/{module}]/{symbol}`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn symbol_properties(
        &self,
        task: &str,
        module: Option<&str>,
        symbol: &str,
    ) -> Result<Item, RwsError> {
        let path = self.dialect.symbol_properties(task, module, symbol);
        let items = self.get_items(&path).await?;
        items
            .into_iter()
            .find(|i| i.class == "rap-sympropvar")
            .ok_or(RwsError::Wire { path, source: WireError::MissingItem { class: "rap-sympropvar" } })
    }

    /// `POST /rw/rapid/tasks/{task}?action=loadmod`, `modulepath=…&replace=…`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn loadmod(&self, task: &str, modulepath: &str, replace: bool) -> Result<(), RwsError> {
        let form = format!("modulepath={}&replace={replace}", wire::encode(modulepath));
        self.post(&self.dialect.task_action(task, "loadmod"), &form).await
    }

    /// `POST /rw/rapid/tasks/{task}?action=unloadmod`, `module=…`.
    ///
    /// # Errors
    /// As [`RwsClient::robtarget`].
    pub async fn unloadmod(&self, task: &str, module: &str) -> Result<(), RwsError> {
        self.post(&self.dialect.task_action(task, "unloadmod"), &format!("module={}", wire::encode(module)))
            .await
    }
}
