//! The PromQL of the Grafana dashboard: every panel target's `expr` (rows included), and the
//! metric selectors behind its `label_values(...)` variables, with Grafana's variables
//! replaced by fixed values so that Prometheus can evaluate them.
use serde_json::Value;

pub struct Query {
    pub panel: String,
    pub kind: String,
    pub expr: String,
}

fn collect(panels: &Value, out: &mut Vec<Query>) {
    for p in panels.as_array().into_iter().flatten() {
        let title = p["title"].as_str().unwrap_or("?").to_string();
        for t in p["targets"].as_array().into_iter().flatten() {
            if let Some(e) = t["expr"].as_str() {
                out.push(Query {
                    panel: title.clone(),
                    kind: p["type"].as_str().unwrap_or("?").into(),
                    expr: e.into(),
                });
            }
        }
        collect(&p["panels"], out);
    }
}

/// Every panel target's expression, as written.
pub fn queries(dash: &Value) -> Vec<Query> {
    let mut out = Vec::new();
    collect(&dash["panels"], &mut out);
    out
}

/// `label_values(selector, label)` of the query variables: (variable, selector, label).
pub fn variable_selectors(dash: &Value) -> Vec<(String, String, String)> {
    let mut out = Vec::new();
    for v in dash["templating"]["list"].as_array().into_iter().flatten() {
        if v["type"] != "query" {
            continue;
        }
        let q = v["query"]["query"].as_str().or_else(|| v["query"].as_str()).unwrap_or("");
        let inner = q.strip_prefix("label_values(").and_then(|s| s.strip_suffix(')'));
        let (sel, label) = inner
            .and_then(|s| s.rsplit_once(','))
            .unwrap_or_else(|| panic!("variable {}: unsupported query {q:?}", v["name"]));
        out.push((v["name"].as_str().unwrap_or("?").into(), sel.trim().into(), label.trim().into()));
    }
    out
}

/// Replaces Grafana's variables: the interval ones with `window`, the query variables with
/// "match all" (their allValue, `.*`). Panics on a variable it does not know.
pub fn substitute(expr: &str, window: &str) -> String {
    let mut e = expr.to_string();
    for (var, val) in [
        ("${__rate_interval}", window),
        ("$__rate_interval", window),
        ("${__interval}", window),
        ("$__interval", window),
        ("${__range}", window),
        ("$__range", window),
        ("${instance}", ".*"),
        ("$instance", ".*"),
    ] {
        e = e.replace(var, val);
    }
    assert!(!e.contains('$'), "unknown Grafana variable left in {e:?}");
    e
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn substitutes_intervals_and_instance() {
        let e = substitute(r#"rate(x{instance=~"$instance"}[$__rate_interval])"#, "30s");
        assert_eq!(e, r#"rate(x{instance=~".*"}[30s])"#);
    }

    #[test]
    #[should_panic(expected = "unknown Grafana variable")]
    fn refuses_unknown_variables() {
        substitute("rate(x[$window])", "30s");
    }
}
