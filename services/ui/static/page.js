// The person's page: renders the state the server sends, sends one command per press.
// Nothing is kept here that the server does not have: a page that reconnects (or whose
// server was restarted) is put back where it was by the first state it receives.
// The last state before the system stops ("done", "paused") is acknowledged, and stays
// shown once the connection is gone; the page goes on trying, so that the next part (a
// study's next condition on the same address) shows up by itself.
"use strict";

const $ = (id) => document.getElementById(id);
const LAST_PHASES = ["done", "paused"];
let socket = null;
let state = null;
let retryMs = 250;
let noticesSeen = null;
let summariesSeen = 0;
let noticeTimer = null;
window.taskprefPhases = [];  // every phase shown, in order (for tests and screenshots)

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  socket = new WebSocket(`${scheme}://${location.host}/ws`);
  socket.onopen = () => { retryMs = 250; };
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "state") {
      // connected once this connection's first state is shown, not the one from before
      document.body.dataset.connected = "true";
      render(message.state);
    } else if (message.type === "refused") {
      notify(`Not taken: ${message.reason}`);
    }
  };
  socket.onclose = () => {
    document.body.dataset.connected = "false";
    setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 4000);
  };
}

function send(command) {
  if (!socket || socket.readyState !== WebSocket.OPEN) {
    notify("Not connected to the robot: try again in a moment.");
    return false;
  }
  socket.send(JSON.stringify(command));
  return true;
}

// A press disables every button until the next state arrives: one press, one command.
let busyTimer = null;
function press(command) {
  if (!send(command)) return;
  document.body.dataset.busy = "true";
  clearTimeout(busyTimer);  // a press the server had nothing to say to frees them anyway
  busyTimer = setTimeout(() => { document.body.dataset.busy = "false"; }, 3000);
}

function render(next) {
  const first = state === null;
  state = next;
  window.taskprefState = state;
  document.body.dataset.busy = "false";
  if (document.body.dataset.phase !== state.phase || first) {
    window.taskprefPhases.push(state.phase);
  }
  document.body.dataset.phase = state.phase;
  if (LAST_PHASES.includes(state.phase)) send({type: "shown", phase: state.phase});
  $("title").textContent = state.title;
  document.title = state.title;
  $("explain").hidden = !state.explain;
  $("ask-learned").hidden = !state.explain;
  const shown = Math.min(state.demo + 1, state.demos);
  $("progress").textContent = ["finished", "done"].includes(state.phase)
    ? `${state.demos} of ${state.demos} demonstrations done`
    : state.reviewing ? `Demonstration ${state.demo} of ${state.demos} done · questions about it`
    : `Demonstration ${shown} of ${state.demos}` + (state.step ? ` · action ${state.step + 1}` : "");
  $("start").textContent = `Start demonstration ${shown}`;
  for (const b of document.querySelectorAll("[data-undo]")) b.hidden = !state.can_undo;
  renderActions();
  renderQuestion();
  renderLines();
  renderSummary();
  $("why").textContent = state.notice || "";
  if (noticesSeen !== null && state.notices > noticesSeen && state.notice) {
    notify(state.notice);
    if (!$("asking").hidden) $("asking").textContent = state.notice;  // no summary coming
  }
  noticesSeen = state.notices;
}

function renderActions() {
  const grid = $("actions");
  if (grid.childElementCount !== state.actions.length) {
    grid.replaceChildren(...state.actions.map((a) => {
      const b = document.createElement("button");
      b.type = "button";
      b.className = "action";
      b.dataset.action = a.id;
      b.textContent = a.label;
      b.addEventListener("click", () => press(
        {type: "action", action: a.id, demo: state.demo, step: state.step}));
      return b;
    }));
  }
  const end = state.end_action;
  $("end").textContent = end ? `${end.label} · end the demonstration` : "End demonstration";
  $("end").dataset.action = end ? end.id : "";
  $("end").disabled = state.performed.length === 0 && state.step === 0;
  const labels = Object.fromEntries(state.actions.map((a) => [a.id, a.label]));
  if (end) labels[end.id] = end.label;
  $("done").textContent = state.performed.length
    ? `So far: ${state.performed.map((id) => labels[id] || id).join(" → ")}`
    : (state.step ? `${state.step} actions so far` : "");
}

function renderQuestion() {
  const q = state.question;
  $("question").textContent = q ? q.text : "";
  const answers = $("answers");
  if (!q) {
    answers.replaceChildren();
    return;
  }
  if (answers.dataset.question === q.id) return;
  answers.dataset.question = q.id;
  answers.classList.toggle("many", q.options.length > 6);  // a graded scale: a grid of them
  answers.replaceChildren(...q.options.map((o) => {
    const b = document.createElement("button");
    b.type = "button";
    b.className = o.answer === "dont_know" ? "answer dont-know" : "answer";
    b.dataset.answer = o.answer;
    b.textContent = o.text;
    b.addEventListener("click", () => press(
      {type: "answer", question_id: q.id, answer: o.answer}));
    return b;
  }));
}

function renderLines() {
  const lines = state.lines;
  const last = lines[lines.length - 1];
  $("said").textContent = last ? last.text : state.opening;
  $("said").classList.toggle("quiet", !last);
  $("said").dataset.role = last ? last.role : "";
  $("earlier").replaceChildren(...lines.slice(0, -1).reverse().slice(0, 3).map((line) => {
    const li = document.createElement("li");
    li.textContent = line.text;
    return li;
  }));
}

function renderSummary() {
  if (state.summaries === summariesSeen || $("summary").hidden) {
    summariesSeen = Math.max(summariesSeen, state.summaries);
    return;
  }
  summariesSeen = state.summaries;
  $("asking").hidden = true;
  $("learned").replaceChildren(...(state.summary || []).map((line) => {
    const li = document.createElement("li");
    li.textContent = line;
    return li;
  }));
}

function notify(text) {
  const box = $("notice");
  box.textContent = text;
  box.hidden = false;
  clearTimeout(noticeTimer);
  noticeTimer = setTimeout(() => { box.hidden = true; }, 4000);
}

$("start").addEventListener("click", () => press(
  {type: "start", demo: state.demo, step: state.step}));
$("end").addEventListener("click", () => press(
  {type: "end", demo: state.demo, step: state.step}));
for (const b of document.querySelectorAll("[data-undo]")) {
  b.addEventListener("click", () => press({type: "undo", demo: state.demo, step: state.step}));
}
$("explain").addEventListener("click", () => {
  $("learned").replaceChildren();
  $("asking").textContent = "Asking the robot\u2026";
  $("asking").hidden = false;
  $("summary").hidden = false;
  if (!send({type: "explain"})) $("summary").hidden = true;
});
$("close").addEventListener("click", () => { $("summary").hidden = true; });

connect();
