// The rig's muscles, in board-channel order (channel i drives muscles[i]), and one colour per
// muscle: the same in the live plots, the sliders, the history and the viser 3D view
// (app/server/viz.py MUSCLE_COLOURS holds the same list; tests/test_browser_muscles.py checks they agree).

export const MUSCLE_COLOURS = ["#1f77b4", "#d9711c", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"];

// Dash patterns for a muscle's line where colour already means something else (the history
// overlay colours by target group): the first two as before (solid, dashed).
export const MUSCLE_DASHES = [undefined, [5, 4], [2, 3], [8, 3, 2, 3], [1, 2], [10, 4], [4, 2, 1, 2], [6, 2]];

// The target shape, wherever it is drawn (θ chart, shape preview, 3D ghost, legends): a colour
// no muscle has (app/server/viz.py TARGET_COLOUR holds the same), dashed where lines can be.
export const TARGET_COLOUR = "#222222";

export function muscleColour(i) {
  return MUSCLE_COLOURS[i % MUSCLE_COLOURS.length];
}

// The muscles from /api/health's `muscles` list ({name, side, span_start_m, span_end_m,
// offset_m, max_pressure_kpa}); a server without that field is the two-muscle arm.
export function rigMuscles(health) {
  const list = Array.isArray(health?.muscles) && health.muscles.length ? health.muscles : null;
  const maxKpa = Number(health?.max_pressure_kpa) || 30;
  const base = list || [
    { name: "muscle1", side: 1, span_start_m: 0, span_end_m: 0.3, offset_m: 0.018, max_pressure_kpa: maxKpa },
    { name: "muscle2", side: -1, span_start_m: 0, span_end_m: 0.3, offset_m: 0.018, max_pressure_kpa: maxKpa },
  ];
  return base.map((m, i) => ({
    ...m,
    index: i,
    channel: i + 1,
    name: m.name || `muscle${i + 1}`,
    max_pressure_kpa: Number(m.max_pressure_kpa) || maxKpa,
    colour: muscleColour(i),
  }));
}

// Muscles for a recorded trial with `n` pressures: the live rig's when the count matches (a
// trial record names its rig but not its muscles), else numbered ones (another rig's trial).
export function musclesFor(n, live) {
  if (Array.isArray(live) && live.length === n) return live;
  return Array.from({ length: n }, (_, i) => ({ name: `muscle${i + 1}`, index: i, channel: i + 1, colour: muscleColour(i) }));
}

// The same list of muscles (names and order)? Panels rebuild only when it changed.
export function sameMuscles(a, b) {
  return Array.isArray(a) && Array.isArray(b) && a.length === b.length && a.every((m, i) => m.name === b[i].name);
}

// A coloured square and the muscle's label ("P1 muscle1"), for legends and form labels.
export function muscleLabel(m) {
  const span = document.createElement("span");
  span.className = "muscle-label";
  span.dataset.muscle = m.name;
  const sw = document.createElement("span");
  sw.className = "swatch";
  sw.style.background = m.colour;
  const p = document.createElement("span");
  p.innerHTML = `P<sub>${m.channel}</sub>`;
  const name = document.createElement("span");
  name.className = "muscle-name";
  name.textContent = m.name;
  span.append(sw, p, name);
  span.title = `channel ${m.channel}: ${m.name}`;
  return span;
}

// A pressure input for one muscle, 0 to its maximum (kPa): the target boxes (type "number")
// and the open-loop sliders (type "range") differ only in type, step, start value and how the
// muscle's colour is shown.
export function pressureInput(m, { id, type, step, value }) {
  const input = document.createElement("input");
  input.id = id;
  input.type = type;
  input.min = "0";
  input.max = String(m.max_pressure_kpa ?? 30);
  input.step = step;
  input.value = value;
  return input;
}
