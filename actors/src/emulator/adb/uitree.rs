//! The UI tree as `uiautomator dump` writes it: an XML `<hierarchy>` of `<node>`s with
//! `text`, `resource-id`, `class`, `package`, `content-desc`, state flags and
//! `bounds="[l,t][r,b]"`. The adb environment parses dumps into [`UiElement`]s (in document
//! order, the order uiautomator draws them); the simulated device writes them.

use thiserror::Error;

use crate::observation::{Bounds, UiElement};

#[derive(Debug, Error)]
pub enum UiDumpError {
    #[error("uiautomator dump is not XML: {0}")]
    Xml(#[from] roxmltree::Error),
    #[error("uiautomator dump has no <hierarchy> root (got {0:?})")]
    NoHierarchy(String),
    #[error("uiautomator dump: node {index} has bounds {bounds:?}, not [l,t][r,b]")]
    Bounds { index: usize, bounds: String },
}

/// Parses a dump. Device output around the XML (`UI hierchary dumped to: …`) is skipped.
pub fn parse(dump: &str) -> Result<Vec<UiElement>, UiDumpError> {
    let start = dump
        .find("<?xml")
        .or_else(|| dump.find("<hierarchy"))
        .unwrap_or(0);
    let end = dump
        .rfind("</hierarchy>")
        .map_or(dump.len(), |i| i + "</hierarchy>".len());
    let doc = roxmltree::Document::parse(&dump[start..end.max(start)])?;
    let root = doc.root_element();
    if root.tag_name().name() != "hierarchy" {
        return Err(UiDumpError::NoHierarchy(root.tag_name().name().to_string()));
    }
    let mut out = Vec::new();
    for (index, n) in root
        .descendants()
        .filter(|n| n.is_element() && n.tag_name().name() == "node")
        .enumerate()
    {
        let attr = |k: &str| n.attribute(k).unwrap_or("").to_string();
        let flag = |k: &str| n.attribute(k) == Some("true");
        let raw = attr("bounds");
        let bounds = Bounds::parse_uiautomator(&raw).ok_or(UiDumpError::Bounds {
            index,
            bounds: raw.clone(),
        })?;
        let class = attr("class");
        out.push(UiElement {
            text: attr("text"),
            content_desc: attr("content-desc"),
            resource_id: attr("resource-id"),
            editable: class.ends_with("EditText"),
            class,
            package: attr("package"),
            bounds,
            clickable: flag("clickable"),
            long_clickable: flag("long-clickable"),
            scrollable: flag("scrollable"),
            checkable: flag("checkable"),
            checked: flag("checked"),
            focused: flag("focused"),
            enabled: n.attribute("enabled") != Some("false"),
        });
    }
    Ok(out)
}

fn escape(s: &str, out: &mut String) {
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\n' => out.push_str("&#10;"),
            '\r' => out.push_str("&#13;"),
            '\t' => out.push_str("&#9;"),
            c => out.push(c),
        }
    }
}

/// Writes a dump of `elements` (flat, in drawing order) as uiautomator does.
pub fn write(elements: &[UiElement]) -> String {
    let mut s = String::from(
        "<?xml version='1.0' encoding='UTF-8' standalone='yes' ?><hierarchy rotation=\"0\">",
    );
    for (i, e) in elements.iter().enumerate() {
        s.push_str(&format!("<node index=\"{i}\" text=\""));
        escape(&e.text, &mut s);
        s.push_str("\" resource-id=\"");
        escape(&e.resource_id, &mut s);
        s.push_str("\" class=\"");
        escape(&e.class, &mut s);
        s.push_str("\" package=\"");
        escape(&e.package, &mut s);
        s.push_str("\" content-desc=\"");
        escape(&e.content_desc, &mut s);
        s.push_str(&format!(
            "\" checkable=\"{}\" checked=\"{}\" clickable=\"{}\" enabled=\"{}\" focusable=\"{}\" focused=\"{}\" scrollable=\"{}\" long-clickable=\"{}\" password=\"false\" selected=\"false\" bounds=\"{}\" />",
            e.checkable,
            e.checked,
            e.clickable,
            e.enabled,
            e.clickable || e.editable,
            e.focused,
            e.scrollable,
            e.long_clickable,
            e.bounds.to_uiautomator()
        ));
    }
    s.push_str("</hierarchy>");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_real_shaped_dump_with_nesting_and_noise() {
        let dump = r#"<?xml version='1.0' encoding='UTF-8' standalone='yes' ?><hierarchy rotation="0"><node index="0" text="" resource-id="" class="android.widget.FrameLayout" package="com.android.settings" content-desc="" checkable="false" checked="false" clickable="false" enabled="true" focusable="false" focused="false" scrollable="false" long-clickable="false" password="false" selected="false" bounds="[0,0][1080,2400]"><node index="0" text="Wi&#8209;Fi &amp; more" resource-id="android:id/title" class="android.widget.EditText" package="com.android.settings" content-desc="" checkable="true" checked="true" clickable="true" enabled="false" focusable="true" focused="false" scrollable="false" long-clickable="false" password="false" selected="false" bounds="[42,300][1038,420]" /></node></hierarchy>UI hierchary dumped to: /dev/tty"#;
        let t = parse(dump).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t[1].text, "Wi\u{2011}Fi & more");
        assert!(t[1].editable && t[1].checked && !t[1].enabled);
        assert_eq!(t[1].bounds, Bounds::new(42, 300, 1038, 420));
        assert!(matches!(
            parse("ERROR: could not get idle state."),
            Err(UiDumpError::Xml(_))
        ));
        assert!(matches!(
            parse("<hierarchy><node bounds=\"[1,2]\"/></hierarchy>"),
            Err(UiDumpError::Bounds { index: 0, .. })
        ));
    }
}
