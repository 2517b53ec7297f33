//! Rendering: templates into responses, and the filters the templates format numbers with.

use axum::http::header::CONTENT_TYPE;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use minijinja::{context, Environment, Value};

use super::templates;
use crate::store::now_ms;

/// Renders `name` with `ctx` as an HTML response.
pub fn render(status: StatusCode, name: &str, ctx: Value) -> Response {
    let rendered = templates().get_template(name).and_then(|t| t.render(ctx));
    match rendered {
        Ok(html) => (status, [(CONTENT_TYPE, "text/html; charset=utf-8")], html).into_response(),
        Err(e) => {
            tracing::error!(template = name, error = %e, "rendering a dashboard page");
            (
                StatusCode::INTERNAL_SERVER_ERROR,
                [(CONTENT_TYPE, "text/plain; charset=utf-8")],
                format!("the page {name} could not be rendered: {e}"),
            )
                .into_response()
        }
    }
}

/// A page that says what went wrong, with the status it goes with.
pub fn page_error(status: StatusCode, message: &str) -> Response {
    render(
        status,
        "base.html",
        context! { title => status.canonical_reason().unwrap_or("error"), error => message },
    )
}

/// A fraction as a percentage with one decimal: 0.2421 → "24.2"; none → "–".
fn pct(v: Option<f64>) -> String {
    v.map_or("–".to_string(), |v| format!("{:.1}", v * 100.0))
}

/// A number with `digits` decimals; none → "–".
fn fixed(v: Option<f64>, digits: Option<usize>) -> String {
    v.map_or("–".to_string(), |v| {
        format!("{v:.*}", digits.unwrap_or(2))
    })
}

/// Seconds as "42 s", "3 min 20 s", "2 h 5 min".
pub fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {} s", s / 60, s % 60),
        _ => format!("{} h {} min", s / 3600, s % 3600 / 60),
    }
}

/// How long ago a time (ms since the epoch) was: "5 s ago".
fn age(ms: i64) -> String {
    format!("{} ago", duration((now_ms() - ms) as f64 / 1000.0))
}

/// Bytes as "812 B", "4.1 MiB".
fn bytes(n: i64) -> String {
    let n = n as f64;
    match n {
        n if n < 1024.0 => format!("{n} B"),
        n if n < 1024.0 * 1024.0 => format!("{:.1} KiB", n / 1024.0),
        n if n < 1024.0 * 1024.0 * 1024.0 => format!("{:.1} MiB", n / 1024.0 / 1024.0),
        n => format!("{:.2} GiB", n / 1024.0 / 1024.0 / 1024.0),
    }
}

pub fn register_filters(env: &mut Environment<'static>) {
    env.add_filter("pct", pct);
    env.add_filter("fixed", fixed);
    env.add_filter("duration", duration);
    env.add_filter("age", age);
    env.add_filter("bytes", bytes);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_formatted_as_the_report_does() {
        assert_eq!(pct(Some(0.2421)), "24.2");
        assert_eq!(pct(None), "–");
        assert_eq!(fixed(Some(1.23456), Some(3)), "1.235");
        assert_eq!(duration(59.4), "59 s");
        assert_eq!(duration(200.0), "3 min 20 s");
        assert_eq!(duration(7500.0), "2 h 5 min");
        assert_eq!(bytes(812), "812 B");
        assert_eq!(bytes(4_300_000), "4.1 MiB");
    }
}
