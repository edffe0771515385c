// Wiring only: the service builds every figure and fragment; this hands them to Plotly
// or to the page as they arrive on the page's event stream (Server-Sent Events).
(function () {
  "use strict";
  const main = document.querySelector("main[data-stream]");
  const status = document.getElementById("live-status");
  document.querySelectorAll("select[data-axis]").forEach(function (select) {
    select.addEventListener("change", function () {
      const query = new URLSearchParams(location.search);
      query.set(select.dataset.axis, select.value);
      location.search = query.toString();
    });
  });
  if (!main) { if (status) { status.textContent = ""; } return; }
  const config = { responsive: true, displaylogo: false };
  let updates = 0;
  function apply(parts) {
    Object.keys(parts).forEach(function (id) {
      const node = document.getElementById("part-" + id);
      const part = parts[id];
      if (!node) { return; }
      if (part.html !== undefined) {
        if (node.classList.contains("js-plotly-plot")) { Plotly.purge(node); }
        node.innerHTML = part.html;
      } else {
        Plotly.react(node, part.figure.data, part.figure.layout, config);
      }
    });
    updates += 1;
    document.body.dataset.updates = String(updates);
  }
  const source = new EventSource(main.dataset.stream);
  source.addEventListener("update", function (event) { apply(JSON.parse(event.data).parts); });
  source.addEventListener("gone", function (event) {
    status.textContent = JSON.parse(event.data).reason;
    status.className = "status gone";
    source.close();
  });
  source.onopen = function () { status.textContent = "live"; status.className = "status live"; };
  source.onerror = function () {
    if (source.readyState !== EventSource.CLOSED) {
      status.textContent = "reconnecting"; status.className = "status idle";
    }
  };
})();
