//! Rendering: the documented XHTML and JSON shapes (RWS 1.0 `div.state`
//! lists and `_embedded._state`, RWS 2.0 HAL `state` / `_embedded.resources`),
//! error bodies (rws.md §1, §10.1, §15). Written by hand, never with the
//! client's parser, so one bug cannot pass both sides.

use super::*;

impl Controller {
    pub(super) fn render(&self, req: &Request, title: &str, items: &[LiItem<'_>]) -> String {
        if req.json() {
            // RWS 2.0 (HAL, rws.md §15): a resource's items in `state`, a
            // collection's (`…-li` items) in `_embedded.resources`, and a
            // success status.
            let collection = !items.is_empty() && items.iter().all(|(class, _, _)| class.ends_with("-li"));
            let mut s = match (req.rws2, collection) {
                (false, _) => format!(
                    "{{\"_links\":{{\"base\":{{\"href\":\"/rw/{}/\"}}}},\"_embedded\":{{\"_state\":[",
                    title
                ),
                (true, false) => format!(
                    "{{\"_links\":{{\"base\":{{\"href\":\"/rw/{}/\"}}}},\"status\":{{\"code\":294912}},\"state\":[",
                    title
                ),
                (true, true) => format!(
                    "{{\"_links\":{{\"base\":{{\"href\":\"/rw/{}/\"}}}},\"status\":{{\"code\":294912}},\"_embedded\":{{\"resources\":[",
                    title
                ),
            };
            for (k, (class, t, fields)) in items.iter().enumerate() {
                if k > 0 {
                    s.push(',');
                }
                s.push_str(&format!("{{\"_type\":{},\"_title\":{}", json_escape(class), json_escape(t)));
                for (f, v) in fields {
                    s.push_str(&format!(",{}:{}", json_escape(f), json_escape(v)));
                    // JSON clients read external axes without the underscore (rws.md §1.2).
                    if let Some(x) = f.strip_prefix("eax_") {
                        if *class == "ms-robtargets" {
                            s.push_str(&format!(",\"eax{x}\":{}", json_escape(v)));
                        }
                    }
                }
                s.push('}');
            }
            s.push_str(if req.rws2 && !collection { "]}" } else { "]}}" });
            s
        } else {
            let mut s = format!(
                "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<html xmlns=\"http://www.w3.org/1999/xhtml\">\n<head><title>{title}</title><base href=\"/rw/{title}/\"/></head>\n<body>\n<div class=\"state\">\n<a href=\"{}\" rel=\"self\"></a>\n<ul>\n",
                xml_escape(&req.path)
            );
            for (class, t, fields) in items {
                s.push_str(&format!("<li class=\"{}\" title=\"{}\">", xml_escape(class), xml_escape(t)));
                for (f, v) in fields {
                    s.push_str(&format!("<span class=\"{}\">{}</span>", xml_escape(f), xml_escape(v)));
                }
                s.push_str("</li>\n");
            }
            s.push_str("</ul>\n</div>\n</body>\n</html>\n");
            s
        }
    }

    pub(super) fn state(&self, req: &Request, title: &str, items: &[LiItem<'_>]) -> Response {
        Response { status: 200, content_type: self.ctype(req), body: self.render(req, title, items) }
    }

    pub(super) fn ctype(&self, req: &Request) -> &'static str {
        match (req.rws2, req.json()) {
            (false, true) => "application/json",
            (false, false) => "application/xhtml+xml;charset=utf-8",
            (true, true) => "application/hal+json;v=2.0",
            (true, false) => "application/xhtml+xml;v=2.0",
        }
    }

    pub(super) fn no_content(&self, req: &Request) -> Response {
        Response { status: 204, content_type: self.ctype(req), body: String::new() }
    }

    /// An error body (`div.status` or `_embedded.status`, rws.md §10.1).
    #[must_use]
    pub fn error(&self, req: &Request, status: u16, code: i64, msg: &str) -> Response {
        let msg = format!("{msg} code:{code} icode:-1");
        let body = if req.json() && req.rws2 {
            format!("{{\"status\":{{\"code\":{code},\"msg\":{}}}}}", json_escape(&msg))
        } else if req.json() {
            format!("{{\"_links\":{{\"base\":{{\"href\":\"\"}}}},\"_embedded\":{{\"status\":{{\"code\":{code},\"msg\":{}}}}}}}", json_escape(&msg))
        } else {
            format!(
                "<html xmlns=\"http://www.w3.org/1999/xhtml\"><head><title>rw</title><base href=\"\"/></head><body><div class=\"status\"><span class=\"code\">{code}</span><span class=\"msg\">{}</span></div></body></html>",
                xml_escape(&msg)
            )
        };
        Response { status, content_type: self.ctype(req), body }
    }
}
