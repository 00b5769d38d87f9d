// The parameter controls, as DOM: one fieldset per filter of a chain and one row per parameter, from
// the parameter specs of the service's describe — a slider for a number with a range, a switch, a
// picker, or a read-only value for a structural parameter — and showing a value on one of them.

function fmt(v, spec) {
  if (typeof v === "number") return (spec.kind === "int" ? String(v) : v.toFixed(Math.abs(v) >= 100 ? 0 : 2)) + (spec.unit ? " " + spec.unit : "");
  return typeof v === "string" ? v : JSON.stringify(v);
}

// show a value on a control built by build() (the element holding data-param)
export function show(input, v) {
  const spec = input._spec;
  if (input.type === "checkbox") input.checked = !!v;
  else if (input.tagName === "SELECT") input.value = v;
  else if (input.type === "range") input.value = v;
  else { input.textContent = fmt(v, spec); return; }
  const out = input.parentElement.querySelector("output");
  if (out) out.textContent = fmt(v, spec);
}

// the controls of a chain into box; onMove(filter, param, value) when the operator moves one
export function build(box, chain, filterSpecs, onMove) {
  box.replaceChildren();
  for (const fname of chain) {
    const specs = filterSpecs[fname] || [];
    const fs = document.createElement("fieldset");
    fs.dataset.filter = fname;
    const lg = document.createElement("legend");
    lg.textContent = fname;
    const la = document.createElement("span");
    la.className = "muted";
    lg.appendChild(la);
    fs.appendChild(lg);
    for (const spec of specs) {
      if (spec.offline_only) continue;
      fs.appendChild(paramRow(fname, spec, onMove));
    }
    box.appendChild(fs);
  }
}

function paramRow(fname, spec, onMove) {
  const row = document.createElement("div");
  row.className = "param";
  const id = `p-${fname}-${spec.name}`;
  const label = document.createElement("label");
  label.htmlFor = id;
  label.textContent = spec.name;
  label.title = (spec.doc || "") + (spec.live ? "" : " (structural: switch preset or edit the config to change it)");
  row.appendChild(label);
  let input;
  const numeric = spec.kind === "float" || spec.kind === "int";
  if (spec.live && numeric && spec.min !== undefined && spec.max !== undefined) {
    input = document.createElement("input");
    input.type = "range";
    input.min = spec.min; input.max = spec.max;
    input.step = spec.kind === "int" ? 1 : (spec.max - spec.min) / 500;
  } else if (spec.live && spec.kind === "bool") {
    input = document.createElement("input");
    input.type = "checkbox";
  } else if (spec.live && spec.kind === "choice") {
    input = document.createElement("select");
    for (const c of spec.choices) {
      const o = document.createElement("option");
      o.value = o.textContent = c;
      input.appendChild(o);
    }
  } else {
    input = document.createElement("span");
    input.className = "fixed";
    input.title = spec.live ? "edit in the config or over /ws/control" : "structural";
  }
  input.id = id;
  input.dataset.param = `${fname}.${spec.name}`;
  input._spec = spec;
  row.appendChild(input);
  const out = document.createElement("output");
  out.htmlFor = id;
  row.appendChild(out);
  if (input.tagName !== "SPAN") {
    input.addEventListener("input", () => {
      const v = input.type === "checkbox" ? input.checked
        : input.type === "range" ? (spec.kind === "int" ? parseInt(input.value, 10) : parseFloat(input.value))
        : input.value;
      out.textContent = fmt(v, spec);
      onMove(fname, spec.name, v);
    });
  }
  return row;
}
