// Small DOM helpers: build elements without innerHTML (every value is text, never markup).
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else if (key in node && typeof value !== "string") node[key] = value;
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === null || value === undefined) continue;
    if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, String(value));
  }
  for (const child of children.flat()) if (child) node.append(child);
  return node;
}

export function table(columns, rows, { id, rowAttrs } = {}) {
  const head = el("thead", {}, el("tr", {}, columns.map((c) => el("th", {}, c.label))));
  const body = el("tbody", { id },
    rows.map((row) => el("tr", rowAttrs ? rowAttrs(row) : {},
      columns.map((c) => {
        const value = c.render ? c.render(row) : row[c.key];
        return el("td", { class: c.class }, value instanceof Node ? value : fmt(value));
      }))));
  return el("table", {}, head, body);
}

export function fmt(value, digits = 3) {
  if (value === null || value === undefined) return "";
  if (typeof value === "number" && !Number.isInteger(value)) return value.toFixed(digits);
  return String(value);
}

export function pct(rate) {
  return rate === null || rate === undefined ? "–" : `${(100 * rate).toFixed(1)} %`;
}

export function errorBox(err) {
  return el("p", { class: "error", role: "alert" }, err instanceof Error ? err.message : String(err));
}

export function statusBadge(status) {
  return el("span", { class: `status status-${status}` }, status);
}
