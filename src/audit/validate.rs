//! A small JSON Schema validator for the keywords the audit's schemas use.
//!
//! Pure. Supported: `type` (string or list), `properties`, `required`,
//! `items`, `const`, `enum`, `oneOf`, `anyOf`, `minimum`, `maximum`,
//! `additionalProperties: false`; annotations (`title`, `description`,
//! `$comment`, `contentEncoding`, `$schema`, `$id`, `default`) are ignored.
//! Any other keyword is reported as unsupported rather than silently
//! accepted. CI cross-checks every message with Python `jsonschema` too.

use serde_json::Value;

const ANNOTATIONS: &[&str] =
    &["title", "description", "$comment", "contentEncoding", "$schema", "$id", "default"];

/// The first place an instance breaks its schema (or the schema uses a
/// keyword this validator does not know).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{path}: {what}")]
pub struct Violation {
    /// The JSON path of the value (`$.a.b[0]`).
    pub path: String,
    /// What is wrong there.
    pub what: String,
}

fn violation(path: &str, what: String) -> Violation {
    Violation { path: path.to_string(), what }
}

/// Validate `instance` against `schema`; the error names the JSON path.
///
/// # Errors
/// The first violation.
pub fn validate(schema: &Value, instance: &Value) -> Result<(), Violation> {
    check(schema, instance, "$")
}

fn type_ok(t: &str, v: &Value) -> bool {
    match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        "number" => v.is_number(),
        "integer" => v.is_i64() || v.is_u64() || v.as_f64().is_some_and(|x| x.fract() == 0.0),
        _ => false,
    }
}

fn check(schema: &Value, v: &Value, path: &str) -> Result<(), Violation> {
    let Some(s) = schema.as_object() else {
        return match schema {
            Value::Bool(true) => Ok(()),
            Value::Bool(false) => Err(violation(path, "no value is allowed here".into())),
            _ => Err(violation(path, "schema is not an object".into())),
        };
    };
    for (k, rule) in s {
        match k.as_str() {
            "type" => {
                let ok = match rule {
                    Value::String(t) => type_ok(t, v),
                    Value::Array(ts) => ts.iter().filter_map(Value::as_str).any(|t| type_ok(t, v)),
                    _ => return Err(violation(path, "bad 'type' in schema".into())),
                };
                if !ok {
                    return Err(violation(path, format!("expected type {rule}, found {}", short(v))));
                }
            }
            "properties" => {
                if let (Some(props), Some(obj)) = (rule.as_object(), v.as_object()) {
                    for (name, sub) in props {
                        if let Some(x) = obj.get(name) {
                            check(sub, x, &format!("{path}.{name}"))?;
                        }
                    }
                }
            }
            "additionalProperties" => {
                if let (Value::Bool(false), Some(obj), Some(props)) =
                    (rule, v.as_object(), s.get("properties").and_then(Value::as_object))
                {
                    if let Some(extra) = obj.keys().find(|k| !props.contains_key(*k)) {
                        return Err(violation(path, format!("unexpected property {extra:?}")));
                    }
                }
            }
            "required" => {
                if let (Some(req), Some(obj)) = (rule.as_array(), v.as_object()) {
                    for r in req.iter().filter_map(Value::as_str) {
                        if !obj.contains_key(r) {
                            return Err(violation(path, format!("missing required property {r:?}")));
                        }
                    }
                }
            }
            "items" => {
                if let Some(arr) = v.as_array() {
                    for (i, x) in arr.iter().enumerate() {
                        check(rule, x, &format!("{path}[{i}]"))?;
                    }
                }
            }
            "const" => {
                if rule != v {
                    return Err(violation(path, format!("expected {rule}, found {}", short(v))));
                }
            }
            "enum" => {
                if !rule.as_array().is_some_and(|a| a.contains(v)) {
                    return Err(violation(path, format!("{} is not one of {rule}", short(v))));
                }
            }
            "oneOf" | "anyOf" => {
                let subs = rule.as_array().ok_or_else(|| violation(path, format!("bad '{k}' in schema")))?;
                let n = subs.iter().filter(|sub| check(sub, v, path).is_ok()).count();
                if (k == "oneOf" && n != 1) || (k == "anyOf" && n == 0) {
                    return Err(violation(path, format!("{} matches {n} of the {k} alternatives", short(v))));
                }
            }
            "minimum" => {
                if let (Some(m), Some(x)) = (rule.as_f64(), v.as_f64()) {
                    if x < m {
                        return Err(violation(path, format!("{x} is below the minimum {m}")));
                    }
                }
            }
            "maximum" => {
                if let (Some(m), Some(x)) = (rule.as_f64(), v.as_f64()) {
                    if x > m {
                        return Err(violation(path, format!("{x} is above the maximum {m}")));
                    }
                }
            }
            other if ANNOTATIONS.contains(&other) => {}
            other => {
                return Err(violation(
                    path,
                    format!("schema keyword {other:?} is not supported by toolcal's validator"),
                ))
            }
        }
    }
    Ok(())
}

fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.len() > 40 {
        format!("{}…", &s[..s.char_indices().nth(40).map(|(i, _)| i).unwrap_or(s.len())])
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn basics() {
        let s = json!({"type": "object", "properties": {"a": {"type": "integer", "minimum": 0}, "b": {"type": "array", "items": {"type": "string"}}}, "required": ["a"]});
        assert!(validate(&s, &json!({"a": 3, "b": ["x"]})).is_ok());
        let e = validate(&s, &json!({"a": -1})).unwrap_err();
        assert_eq!((e.path.as_str(), e.what.as_str()), ("$.a", "-1 is below the minimum 0"));
        assert!(validate(&s, &json!({"b": []})).unwrap_err().to_string().contains("missing"));
        assert!(validate(&s, &json!({"a": 1, "b": [1]})).unwrap_err().to_string().contains("$.b[0]"));
        assert!(validate(&s, &json!({"a": 1.5})).is_err());
        let e = json!({"oneOf": [{"const": 1}, {"const": 2}]});
        assert!(validate(&e, &json!(2)).is_ok());
        assert!(validate(&e, &json!(3)).is_err());
        assert!(validate(&json!({"pattern": "x"}), &json!("x"))
            .unwrap_err()
            .to_string()
            .contains("not supported"));
    }
}
