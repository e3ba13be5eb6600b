// The job launcher: a form built from the chosen kind's config JSON schema (GET /job-kinds); only the fields the
// user changed are sent, so the server fills in (and stores) every default. A discriminated union (train_policy's
// representation) is a choice of its kinds with the chosen kind's own fields below it.
import { get, post } from "../api.js";
import { el, errorBox } from "../dom.js";

function resolve(schema, root) {
  if (schema && schema.$ref) {
    const name = schema.$ref.split("/").pop();
    return { ...(root.$defs || {})[name], ...schema, $ref: undefined };
  }
  return schema || {};
}

// (schema of the value, whether null is allowed)
function unwrap(schema, root) {
  schema = resolve(schema, root);
  const options = schema.anyOf || schema.oneOf;
  if (options) {
    const real = options.filter((o) => o.type !== "null");
    if (real.length === 1) return [{ ...resolve(real[0], root), default: schema.default, description: schema.description, title: schema.title }, real.length < options.length];
    return [{ ...schema, type: "json" }, real.length < options.length];
  }
  return [schema, false];
}

// The kinds of a discriminated union, in the order of its members.
function unionKinds(schema, root) {
  const tag = schema.discriminator.propertyName;
  return (schema.oneOf || schema.anyOf).flatMap((member) => {
    const prop = (resolve(member, root).properties || {})[tag] || {};
    return prop.enum || (prop.const !== undefined ? [prop.const] : []);
  });
}

// A union's field: reads {tag: kind, ...the chosen kind's fields the user changed}; its `def` is the default kind
// alone, so an untouched union is not sent.
function unionFor(name, schema, root) {
  const tag = schema.discriminator.propertyName;
  const mapping = schema.discriminator.mapping;
  const kinds = unionKinds(schema, root);
  const chosen = (schema.default || {})[tag] ?? kinds[0];
  const id = `field-${name}`;
  const select = el("select", { id, name },
    kinds.map((k) => el("option", { value: JSON.stringify(k), selected: k === chosen }, String(k))));
  const members = el("div", { class: "union-fields", id: `${id}-fields` });
  let inner = [];
  function build() {
    const member = resolve({ $ref: mapping[JSON.parse(select.value)] }, root);
    inner = Object.entries(member.properties || {}).filter(([key]) => key !== tag)
      .map(([key, prop]) => inputFor(key, prop, root, `${name}-`));
    members.replaceChildren(...inner.map((f) => f.row));
  }
  select.addEventListener("change", build);
  build();
  const read = () => {
    const value = { [tag]: JSON.parse(select.value) };
    for (const f of inner) {
      const v = f.read();
      if (JSON.stringify(v) !== JSON.stringify(f.def ?? null)) value[f.name] = v;
    }
    return value;
  };
  const row = el("div", { class: "union" },
    el("div", { class: "field" }, el("label", { for: id }, name), select,
      el("span", { class: "muted" }, schema.description || "")),
    members);
  return { name, def: { [tag]: chosen }, read, row };
}

// The input of field `name` (its id: field-<prefix><name>).
function inputFor(name, raw, root, prefix = "") {
  const whole = resolve(raw, root);
  if (whole.discriminator && (whole.oneOf || whole.anyOf)) return unionFor(name, whole, root);
  const [schema, nullable] = unwrap(raw, root);
  const id = `field-${prefix}${name}`;
  const def = schema.default !== undefined ? schema.default : raw.default;
  let input;
  let read;
  if (schema.enum) {
    input = el("select", { id, name },
      nullable ? el("option", { value: "" }, "(none)") : null,
      schema.enum.map((v) => el("option", { value: JSON.stringify(v), selected: v === def }, String(v))));
    read = () => (input.value === "" ? null : JSON.parse(input.value));
  } else if (schema.type === "boolean" && !nullable) {
    input = el("input", { id, name, type: "checkbox", checked: Boolean(def) });
    read = () => input.checked;
  } else if (schema.type === "boolean") {
    input = el("select", { id, name }, ["", "true", "false"].map((v) =>
      el("option", { value: v, selected: String(def ?? "") === v }, v || "(default: none)")));
    read = () => (input.value === "" ? null : input.value === "true");
  } else if (schema.type === "integer" || schema.type === "number") {
    input = el("input", { id, name, type: "number", step: schema.type === "integer" ? "1" : "any",
      min: schema.minimum ?? schema.exclusiveMinimum, max: schema.maximum ?? schema.exclusiveMaximum,
      value: def ?? "", placeholder: nullable ? "(none)" : "" });
    read = () => (input.value === "" ? null : Number(input.value));
  } else if (schema.type === "string") {
    input = el("input", { id, name, type: "text", value: def ?? "", maxlength: schema.maxLength });
    read = () => (input.value === "" && nullable ? null : input.value);
  } else {
    input = el("textarea", { id, name, rows: 2, class: "json", placeholder: "JSON" },
      def === undefined || def === null ? "" : JSON.stringify(def));
    read = () => {
      const text = input.value.trim();
      if (text === "") return null;
      try { return JSON.parse(text); } catch (_) { throw new Error(`${name}: not valid JSON`); }
    };
  }
  const help = schema.description || raw.description || "";
  const label = el("label", { for: id }, name);
  return { name, def, read, row: el("div", { class: "field" }, label, input,
    el("span", { class: "muted" }, help, nullable ? " (optional)" : "")) };
}

export async function launchPage() {
  const kinds = await get("/job-kinds");
  const wanted = new URLSearchParams(location.hash.split("?")[1] || "").get("kind");
  const kindSelect = el("select", { id: "job-kind", name: "kind" }, kinds.map((k) =>
    el("option", { value: k.name, selected: k.name === wanted }, k.name)));
  const description = el("p", { class: "muted", id: "job-kind-description" });
  const fields = el("fieldset", { id: "config-fields" });
  const priority = el("input", { id: "job-priority", type: "number", value: 0, step: 1, min: -1000, max: 1000 });
  const after = el("input", { id: "job-depends-on", type: "text", placeholder: "e.g. 3, 4" });
  const message = el("div", { id: "launch-message" });
  let current = [];

  function build() {
    const kind = kinds.find((k) => k.name === kindSelect.value);
    description.textContent = kind.description;
    const schema = kind.config_schema;
    current = Object.entries(schema.properties || {}).map(([name, prop]) => inputFor(name, prop, schema));
    fields.replaceChildren(el("legend", {}, `${kind.name} config`), ...current.map((f) => f.row));
  }

  async function submit(event) {
    event.preventDefault();
    try {
      const config = {};
      for (const f of current) {
        const value = f.read();
        if (JSON.stringify(value) !== JSON.stringify(f.def ?? null)) config[f.name] = value;
      }
      const depends = after.value.split(/[\s,]+/).filter(Boolean).map(Number);
      const job = await post("/jobs", { kind: kindSelect.value, config, priority: Number(priority.value || 0),
        depends_on: depends });
      message.replaceChildren(el("p", { class: "ok" }, `queued job #${job.id}`));
      location.hash = `#/jobs/${job.id}`;
    } catch (err) {
      message.replaceChildren(errorBox(err));
    }
  }

  kindSelect.addEventListener("change", build);
  build();
  const form = el("form", { id: "launch-form", class: "launcher", onsubmit: submit },
    el("div", { class: "field" }, el("label", { for: "job-kind" }, "job kind"), kindSelect, description),
    fields,
    el("div", { class: "field" }, el("label", { for: "job-priority" }, "priority"), priority,
      el("span", { class: "muted" }, "higher runs first")),
    el("div", { class: "field" }, el("label", { for: "job-depends-on" }, "run after jobs"), after,
      el("span", { class: "muted" }, "ids of jobs that must succeed first")),
    el("button", { type: "submit", id: "launch-submit" }, "Queue job"), message);
  return { node: el("section", { id: "launch" }, el("h2", {}, "Launch a job"), form) };
}
