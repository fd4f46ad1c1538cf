// The operator console's two conveniences; every form still works without them.
"use strict";

(function () {
  // a form with data-confirm (abort) asks before it is sent
  document.querySelectorAll("form[data-confirm]").forEach((form) => {
    form.addEventListener("submit", (event) => {
      if (!window.confirm(form.dataset.confirm)) event.preventDefault();
    });
  });

  // the garment list shows the chosen category's garments only; hidden ones are unticked
  const category = document.getElementById("category");
  if (!category) return;
  const filter = () => {
    document.querySelectorAll(".garment[data-category]").forEach((row) => {
      row.hidden = row.dataset.category !== category.value;
      if (row.hidden) row.querySelector("input").checked = false;
    });
  };
  category.addEventListener("change", filter);
  filter();
})();
